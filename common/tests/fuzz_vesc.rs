//! Bad input for the VESC codec (issue 12): random byte streams, mutated valid frames (bit flips, truncation,
//! a wrong length, a wrong CRC, a wrong end byte) and valid frames between garbage, fed in random chunks. The
//! decoder must never panic, must find every valid frame after garbage, and must not slow to a crawl on a
//! stream built to make it search; `Packet::decode` must answer every payload with a packet or a typed
//! error. Seeded: the same cases on every run.

use std::time::{Duration, Instant};

use fkd_common::vesc::{crc16, FrameDecoder, FwVersion, Packet, VescError, MAX_FRAME, MAX_PAYLOAD};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x_f4d_12_4), failure_persistence: None, ..Config::default() }
}

fn arb_packet() -> impl Strategy<Value = Packet> {
    prop_oneof![
        Just(Packet::FwVersionRequest),
        Just(Packet::GetValuesRequest),
        Just(Packet::Alive),
        any::<i32>().prop_map(Packet::SetRpm),
        (0i16..=1000).prop_map(|p| Packet::SetServoPos(p as f64 / 1000.0)),
        any::<i32>().prop_map(Packet::SetCurrentBrakeMa),
        (any::<i32>(), any::<u8>()).prop_map(|(rpm, fault)| Packet::Values(fkd_common::vesc::Values {
            rpm: rpm as f64,
            fault_code: fault,
            ..Default::default()
        })),
        (any::<u8>(), any::<u8>(), "[A-Za-z0-9_]{0,20}", any::<[u8; 12]>())
            .prop_map(|(a, b, n, u)| Packet::FwVersion(FwVersion::new(a, b, &n, u))),
    ]
}

/// Ways to damage one frame so that it is no longer valid.
#[derive(Debug, Clone)]
enum Damage {
    /// Flip one bit of the payload or of the CRC (CRC-16 catches every single-bit error).
    FlipBit { at: usize, bit: u8 },
    /// Cut the frame after `keep` bytes.
    Truncate { keep: usize },
    /// Add `delta` (not 0) to the length byte.
    Length { delta: u8 },
    /// Replace the CRC by a different value.
    Crc { xor: u16 },
    /// Replace the end byte (0x03) by another byte.
    End { byte: u8 },
}

fn arb_damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(at, bit)| Damage::FlipBit { at, bit }),
        any::<usize>().prop_map(|keep| Damage::Truncate { keep }),
        (1u8..=255).prop_map(|delta| Damage::Length { delta }),
        (1u16..=u16::MAX).prop_map(|xor| Damage::Crc { xor }),
        any::<u8>().prop_filter("not the end byte", |b| *b != 0x03).prop_map(|byte| Damage::End { byte }),
    ]
}

/// The frame of `p` damaged by `d` (every packet here has a short header: payloads under 256 bytes).
fn damage(p: Packet, d: &Damage) -> Vec<u8> {
    let mut f = p.to_frame();
    let n = f.len();
    match *d {
        Damage::FlipBit { at, bit } => {
            let at = 2 + at % (n - 3); // payload and CRC bytes
            f[at] ^= 1 << bit;
        }
        Damage::Truncate { keep } => f.truncate(keep % n),
        Damage::Length { delta } => f[1] = f[1].wrapping_add(delta),
        Damage::Crc { xor } => {
            let crc = u16::from_be_bytes([f[n - 3], f[n - 2]]) ^ xor;
            f[n - 3..n - 1].copy_from_slice(&crc.to_be_bytes());
        }
        Damage::End { byte } => f[n - 1] = byte,
    }
    f
}

/// Feeds `stream` in chunks of `chunk` bytes; every payload the decoder reports must decode without a panic.
fn decode_stream(stream: &[u8], chunk: usize) -> (Vec<Vec<u8>>, FrameDecoder) {
    let mut d = FrameDecoder::new();
    let mut got = Vec::new();
    for c in stream.chunks(chunk.max(1)) {
        d.feed(c, |p| {
            assert!(!p.is_empty() && p.len() <= MAX_PAYLOAD, "payload of {} bytes", p.len());
            let _ = Packet::decode(p);
            got.push(p.to_vec());
        });
        assert!(d.pending() <= 2 * MAX_FRAME, "the decoder holds {} bytes", d.pending());
    }
    assert_eq!(d.stats().frames, got.len() as u64);
    (got, d)
}

fn payload(p: Packet) -> Vec<u8> {
    let mut out = [0u8; MAX_PAYLOAD];
    let n = p.encode_payload(&mut out);
    out[..n].to_vec()
}

proptest! {
    #![proptest_config(config(400))]

    /// Random bytes: no panic, no payload reported that does not carry its CRC, bounded buffering.
    #[test]
    fn random_streams_never_panic(
        bytes in proptest::collection::vec(any::<u8>(), 0..3000),
        chunk in 1usize..700,
    ) {
        let (got, d) = decode_stream(&bytes, chunk);
        // Every reported payload sits in the stream as a frame with its CRC.
        for p in &got {
            let crc = crc16(p).to_be_bytes();
            let mut frame = p.clone();
            frame.extend_from_slice(&crc);
            frame.push(0x03);
            prop_assert!(bytes.windows(frame.len()).any(|w| w == frame.as_slice()));
        }
        prop_assert!(d.stats().garbage_bytes <= bytes.len() as u64);
    }

    /// Random bytes heavy in start bytes and plausible lengths (what makes the decoder search).
    #[test]
    fn start_byte_heavy_streams_never_panic(
        bytes in proptest::collection::vec(prop_oneof![Just(0x02u8), Just(0x03u8), Just(0x01u8), Just(0xffu8), any::<u8>()], 0..3000),
        chunk in 1usize..64,
    ) {
        decode_stream(&bytes, chunk);
    }

    /// Every payload, valid or not, is a packet or a typed error; an error's message names the command.
    #[test]
    fn random_payloads_decode_or_name_the_problem(p in proptest::collection::vec(any::<u8>(), 0..600)) {
        match Packet::decode(&p) {
            Ok(_) => {}
            Err(e) => {
                let msg = e.to_string();
                match e {
                    VescError::PayloadLength(n) => prop_assert!(n == 0 && p.is_empty(), "{msg}"),
                    VescError::Truncated { id, len, need } => {
                        prop_assert!(id == p[0] && len == p.len() && need > len);
                        prop_assert!(msg.contains(&format!("command {id}")) && msg.contains("expected at least"), "{msg}");
                    }
                    VescError::UnknownCommand(id) => {
                        prop_assert_eq!(id, p[0]);
                        prop_assert!(msg.contains(&id.to_string()), "{msg}");
                    }
                    VescError::BufferTooSmall { .. } => prop_assert!(false, "decode cannot run out of buffer: {msg}"),
                }
            }
        }
    }

    /// A damaged frame is never reported as its original, and the valid frame right after it is found.
    #[test]
    fn a_damaged_frame_then_a_valid_one(
        p in arb_packet(),
        d in arb_damage(),
        next in arb_packet(),
        chunk in 1usize..80,
    ) {
        let mut stream = damage(p, &d);
        stream.extend(next.to_frame());
        let (got, _) = decode_stream(&stream, chunk);
        prop_assert!(!got.is_empty(), "{d:?}: the valid frame after it was lost");
        prop_assert_eq!(got.last().unwrap(), &payload(next), "{:?}", d);
        if let Damage::FlipBit { .. } | Damage::Crc { .. } | Damage::End { .. } = d {
            prop_assert_eq!(got.len(), 1, "{:?}: the damaged frame was reported", d);
        }
    }

    /// Valid frames between damaged frames and random garbage: exactly the valid frames, in order.
    #[test]
    fn valid_frames_among_damaged_ones_and_garbage(
        parts in proptest::collection::vec(
            (proptest::collection::vec(any::<u8>(), 0..30), proptest::option::of((arb_packet(), arb_damage())), arb_packet()),
            1..12,
        ),
        chunk in 1usize..200,
    ) {
        let mut stream = Vec::new();
        let mut want = Vec::new();
        for (garbage, damaged, p) in &parts {
            stream.extend_from_slice(garbage);
            if let Some((q, d)) = damaged {
                stream.extend(damage(*q, d));
            }
            stream.extend(p.to_frame());
            want.push(payload(*p));
        }
        let (got, _) = decode_stream(&stream, chunk);
        // Every valid frame, in order (a damaged one that is a cut-off prefix may not add one).
        let mut it = got.iter();
        for w in &want {
            prop_assert!(it.any(|g| g == w), "missing {w:02x?} in {got:02x?}");
        }
        prop_assert!(got.len() <= want.len() + parts.len());
    }
}

/// A stream built to make the decoder search: a header that announces the longest payload, then start bytes
/// whose frames fit in the window, end in the end byte and fail the CRC, so every search computes CRCs. Fed
/// byte by byte it must still decode far faster than a serial port delivers (115200 baud is 11.5 kB/s) and
/// find the valid frame at the end. Before the decoder remembered its last search, each byte cost up to 130
/// CRCs of 254 bytes here.
#[test]
fn an_adversarial_stream_fed_byte_by_byte_is_decoded_quickly() {
    let mut stream = Vec::new();
    for _ in 0..8 {
        stream.extend_from_slice(&[0x03, 0x02, 0x00]); // announces 512 bytes
        for _ in 0..130 {
            // 0x02 0xfe: 254 bytes announced, whose end byte lands on the 0x03 of a later group.
            stream.extend_from_slice(&[0x02, 0xfe, 0x03, 0x01]);
        }
    }
    let valid = Packet::SetRpm(777).to_frame();
    stream.extend_from_slice(&valid);
    let t = Instant::now();
    let mut d = FrameDecoder::new();
    let mut got = Vec::new();
    for b in &stream {
        d.feed(std::slice::from_ref(b), |p| got.push(p.to_vec()));
    }
    let took = t.elapsed();
    assert_eq!(got.last(), Some(&payload(Packet::SetRpm(777))));
    let rate = stream.len() as f64 / took.as_secs_f64();
    println!("{} bytes byte by byte in {took:?}: {rate:.0} B/s", stream.len());
    // Even unoptimized it keeps up with the serial port (measured in a debug build: 1.3 kB/s before the
    // decoder remembered its last search, 32 kB/s after; the release build is several times faster).
    assert!(took < Duration::from_secs(5) && rate > 11_520.0, "{} bytes took {took:?} ({rate:.0} B/s)", stream.len());
}
