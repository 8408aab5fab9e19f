//! Bad input for recordings (issue 12): random bytes, a valid recording cut anywhere or with bytes flipped or
//! overwritten, a wrong magic or format version, and length fields that claim far more than the file holds
//! (a header of 4 GiB, a string of 2^60 bytes inside the header). Opening must be a typed `RecordError`
//! naming the file, or a reader that yields a prefix of the records written and says where and why it
//! stopped; nothing may panic, hang or allocate what a damaged length claims. Seeded.

use std::path::{Path, PathBuf};

use fkd_common::record::{Header, Reader, Record, RecordError, Writer, FORMAT_VERSION, MAGIC};
use fkd_common::{Actuation, Control, ControlPlan, SensorSample};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x_5ec_12), failure_persistence: None, ..Config::default() }
}

const NAME: &str = "fuzz.fkdlog";

fn header(version: u32) -> Header {
    Header {
        format_version: version,
        start_t_ns: 5,
        start_unix_s: 1.5,
        writer: "fuzz".into(),
        prefix: "fkd".into(),
        config_toml: "[ipc]\nprefix = \"fkd\"\n".into(),
    }
}

fn records() -> Vec<Record> {
    let mut v = Vec::new();
    for i in 0..12u64 {
        v.push(Record::Sensor(SensorSample { seq: i, t_meas_ns: i * 5, ..Default::default() }));
        let mut plan = ControlPlan { seq: i, len: 3, ..Default::default() };
        plan.controls[2] = Control { v: i as f64, omega: -1.0 };
        v.push(Record::Plan(Box::new(plan)));
        v.push(Record::Actuation(Actuation { seq: i, erpm: 1234.5, ..Default::default() }));
    }
    v
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("fkd_fuzz_record_{}_{name}", std::process::id()))
}

/// The bytes of a recording of [`records`] with a header of `version`.
fn recording(version: u32) -> Vec<u8> {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let p = tmp(&format!("valid{version}_{n}"));
    let mut w = Writer::create(&p, &header(version)).unwrap();
    for r in records() {
        w.write_record(&r).unwrap();
    }
    w.flush().unwrap();
    drop(w);
    let bytes = std::fs::read(&p).unwrap();
    let _ = std::fs::remove_file(&p);
    bytes
}

/// Reads `bytes` to the end: an error names the file; records are a prefix of what was written (at most
/// one per 9 bytes, so reading ends), and an early stop says where.
fn read_all(bytes: &[u8]) -> Result<Option<Vec<Record>>, TestCaseError> {
    match Reader::from_bytes(Path::new(NAME), bytes.to_vec()) {
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.contains(NAME), "{msg}");
            prop_assert!(!matches!(e, RecordError::Encode { .. } | RecordError::Io { .. }), "{msg}");
            Ok(None)
        }
        Ok(mut r) => {
            let mut got = Vec::new();
            for rec in r.by_ref() {
                got.push(rec);
                prop_assert!(got.len() <= bytes.len() / 9, "more records than bytes allow");
            }
            prop_assert!(r.offset() <= bytes.len() as u64);
            if let Some(cut) = r.cut() {
                prop_assert!(cut.offset <= bytes.len() as u64 && !cut.reason.is_empty());
            } else {
                prop_assert_eq!(r.offset(), bytes.len() as u64, "stopped early without saying why");
            }
            Ok(Some(got))
        }
    }
}

proptest! {
    #![proptest_config(config(300))]

    #[test]
    fn random_bytes_are_an_error_naming_the_file(bytes in proptest::collection::vec(any::<u8>(), 0..600), magic in any::<bool>()) {
        let mut b = if magic { MAGIC.to_vec() } else { Vec::new() };
        b.extend_from_slice(&bytes);
        read_all(&b)?;
    }

    /// A valid recording cut anywhere: every complete record before the cut.
    #[test]
    fn a_cut_recording_reads_up_to_the_cut(cut in any::<prop::sample::Index>()) {
        let full = recording(FORMAT_VERSION);
        let all = records();
        let cut = cut.index(full.len() + 1);
        if let Some(got) = read_all(&full[..cut])? {
            prop_assert_eq!(&got[..], &all[..got.len()]);
        }
    }

    /// A valid recording with bytes flipped or overwritten: an error, or a prefix of the records.
    #[test]
    fn a_damaged_recording_reads_a_prefix(edits in proptest::collection::vec((any::<prop::sample::Index>(), 1u8..=255, any::<bool>()), 1..6)) {
        let mut b = recording(FORMAT_VERSION);
        for (at, x, overwrite) in &edits {
            let i = at.index(b.len());
            if *overwrite { b[i] = *x } else { b[i] ^= *x }
        }
        if let Some(got) = read_all(&b)? {
            let all = records();
            prop_assert!(got.len() <= all.len() && got[..] == all[..got.len()], "a damaged record was read");
        }
    }

    /// Random bytes after a valid header: records stop at the first one that is not whole and intact.
    #[test]
    fn garbage_after_a_valid_header(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
        let full = recording(FORMAT_VERSION);
        let header_end = 8 + 4 + u32::from_le_bytes(full[8..12].try_into().unwrap()) as usize + 4;
        let mut b = full[..header_end].to_vec();
        b.extend_from_slice(&bytes);
        prop_assert!(read_all(&b)?.is_some());
    }
}

/// A header with a valid CRC whose first string claims `len` bytes.
fn header_claiming(len: u64) -> Vec<u8> {
    let mut h = vec![FORMAT_VERSION as u8, 5];
    h.extend_from_slice(&1.5f64.to_le_bytes());
    h.push(253); // bincode varint: a u64 follows
    h.extend_from_slice(&len.to_le_bytes());
    h.extend_from_slice(b"fuzz");
    let mut b = MAGIC.to_vec();
    b.extend_from_slice(&(h.len() as u32).to_le_bytes());
    b.extend_from_slice(&h);
    b.extend_from_slice(&crc32fast::hash(&h).to_le_bytes());
    b
}

#[test]
fn length_fields_that_claim_too_much_are_errors_not_allocations() {
    // Before the fix a string of 2^60 bytes was allocated in full before reading: the process aborted.
    for len in [1u64 << 60, 1 << 40, u64::MAX, 1 << 31] {
        let e = Reader::from_bytes(Path::new(NAME), header_claiming(len)).err().expect("a damaged header");
        assert!(matches!(e, RecordError::Header { .. }) && e.to_string().contains(NAME), "{e}");
        println!("{e}");
    }
    // A header length of 4 GiB, and of 10 MB in a 40-byte file.
    for len in [u32::MAX, 10_000_000] {
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&len.to_le_bytes());
        b.extend_from_slice(&[0; 28]);
        let e = Reader::from_bytes(Path::new(NAME), b).err().expect("a damaged header").to_string();
        assert!(e.contains(NAME) && e.contains(&format!("header length {len}")), "{e}");
    }
    // The same through a file.
    let p = tmp("huge");
    std::fs::write(&p, header_claiming(1 << 60)).unwrap();
    let e = Reader::open(&p).err().expect("a damaged header").to_string();
    assert!(e.contains(p.to_str().unwrap()) && e.contains("header is damaged"), "{e}");
    let _ = std::fs::remove_file(&p);
}

#[test]
fn wrong_magic_and_version_are_named() {
    let mut b = recording(FORMAT_VERSION);
    b[7] ^= 0xff; // the magic's last byte is the format's generation
    let e = Reader::from_bytes(Path::new(NAME), b).err().expect("not a recording").to_string();
    assert!(e.contains(NAME) && e.contains("not an Optim-FKD recording"), "{e}");
    let e = Reader::from_bytes(Path::new(NAME), recording(FORMAT_VERSION + 1)).err().expect("a newer version");
    assert!(matches!(e, RecordError::Version { found, .. } if found == FORMAT_VERSION + 1), "{e}");
    assert!(e.to_string().contains(NAME) && e.to_string().contains(&format!("version {FORMAT_VERSION}")), "{e}");
    // A record of an unknown stream, with a valid CRC: named in the cut.
    let mut b = recording(FORMAT_VERSION);
    let header_end = 8 + 4 + u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize + 4;
    b.truncate(header_end);
    let rec = [99u8, 1, 0, 0, 0, 7];
    b.extend_from_slice(&rec);
    b.extend_from_slice(&crc32fast::hash(&rec).to_le_bytes());
    let mut r = Reader::from_bytes(Path::new(NAME), b).unwrap();
    assert!(r.next_record().is_none());
    let cut = r.cut().unwrap();
    assert!(cut.reason.contains("unknown stream tag 99") && cut.offset == header_end as u64, "{cut:?}");
}
