//! The VESC UART protocol: framing, CRC, the commands this project speaks, and a streaming decoder.
//!
//! Frame: `0x02 len | payload | crc16 | 0x03` for payloads up to 255 bytes, `0x03 lenHi lenLo | ... ` above.
//! The CRC is CRC-16/XMODEM of the payload, big-endian. Payload byte 0 is the command id; fields are
//! big-endian, scaled integers as in the VESC firmware (`buffer_append_float32(x, scale)` = `i32(x*scale)`).
//!
//! Nothing here allocates: frames are written into caller buffers and decoded payloads are lent to a
//! callback.

/// Command ids (VESC firmware `COMM_PACKET_ID`).
pub mod id {
    pub const FW_VERSION: u8 = 0;
    pub const GET_VALUES: u8 = 4;
    pub const SET_CURRENT_BRAKE: u8 = 7;
    pub const SET_RPM: u8 = 8;
    pub const SET_SERVO_POS: u8 = 12;
    pub const ALIVE: u8 = 30;
}

/// The largest payload the VESC firmware accepts.
pub const MAX_PAYLOAD: usize = 512;
/// The largest frame: 3 header bytes + payload + 2 CRC bytes + end byte.
pub const MAX_FRAME: usize = MAX_PAYLOAD + 6;

/// CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final xor).
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &b in data {
        crc = (crc << 8) ^ CRC16_TABLE[((crc >> 8) as u8 ^ b) as usize];
    }
    crc
}

/// [`crc16`] a byte at a time: the CRC of each byte value.
const CRC16_TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut k = 0;
        while k < 8 {
            crc = if crc & 0x8000 != 0 { (crc << 1) ^ 0x1021 } else { crc << 1 };
            k += 1;
        }
        t[i] = crc;
        i += 1;
    }
    t
};

/// Errors of encoding or decoding a payload.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VescError {
    #[error("payload of {0} bytes is empty or longer than the VESC maximum of {MAX_PAYLOAD}")]
    PayloadLength(usize),
    #[error("output buffer of {have} bytes is too small for a {need}-byte frame")]
    BufferTooSmall { have: usize, need: usize },
    #[error("command {id}: payload of {len} bytes is too short (expected at least {need})")]
    Truncated { id: u8, len: usize, need: usize },
    #[error("unknown or unsupported command id {0}")]
    UnknownCommand(u8),
}

/// Writes `payload` as one frame into `out`; returns the frame length.
pub fn encode_frame(payload: &[u8], out: &mut [u8]) -> Result<usize, VescError> {
    let n = payload.len();
    if n == 0 || n > MAX_PAYLOAD {
        return Err(VescError::PayloadLength(n));
    }
    let header = if n <= 255 { 2 } else { 3 };
    let need = header + n + 3;
    if out.len() < need {
        return Err(VescError::BufferTooSmall { have: out.len(), need });
    }
    if header == 2 {
        out[0] = 0x02;
        out[1] = n as u8;
    } else {
        out[0] = 0x03;
        out[1] = (n >> 8) as u8;
        out[2] = (n & 0xff) as u8;
    }
    out[header..header + n].copy_from_slice(payload);
    let crc = crc16(payload);
    out[header + n] = (crc >> 8) as u8;
    out[header + n + 1] = (crc & 0xff) as u8;
    out[header + n + 2] = 0x03;
    Ok(need)
}

/// `GET_VALUES` reply fields (VESC firmware 3.x–6.x order; fields after `fault_code` are optional on the
/// wire and read as 0 when absent).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Values {
    pub temp_fet: f64,
    pub temp_motor: f64,
    pub avg_motor_current: f64,
    pub avg_input_current: f64,
    pub avg_id: f64,
    pub avg_iq: f64,
    pub duty: f64,
    pub rpm: f64,
    pub input_voltage: f64,
    pub amp_hours: f64,
    pub amp_hours_charged: f64,
    pub watt_hours: f64,
    pub watt_hours_charged: f64,
    pub tachometer: i32,
    pub tachometer_abs: i32,
    pub fault_code: u8,
    pub pid_pos: f64,
    pub controller_id: u8,
}

/// `FW_VERSION` reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FwVersion {
    pub major: u8,
    pub minor: u8,
    /// Hardware name, NUL-terminated on the wire; `name_len` bytes of `name` are valid.
    pub name: [u8; 32],
    pub name_len: u8,
    pub uuid: [u8; 12],
}

impl FwVersion {
    pub fn new(major: u8, minor: u8, name: &str, uuid: [u8; 12]) -> Self {
        let mut n = [0u8; 32];
        let bytes = name.as_bytes();
        let len = bytes.len().min(31);
        n[..len].copy_from_slice(&bytes[..len]);
        Self { major, minor, name: n, name_len: len as u8, uuid }
    }
    pub fn name(&self) -> &str {
        core::str::from_utf8(&self.name[..self.name_len as usize]).unwrap_or("?")
    }
}

/// A packet of the subset of the protocol this project uses. Requests and replies of `FW_VERSION` and
/// `GET_VALUES` share an id: a one-byte payload is the request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Packet {
    FwVersionRequest,
    FwVersion(FwVersion),
    GetValuesRequest,
    Values(Values),
    /// Electrical RPM.
    SetRpm(i32),
    /// Servo position in [0, 1] (sent as `i16(pos * 1000)`).
    SetServoPos(f64),
    /// Brake current in milliamperes.
    SetCurrentBrakeMa(i32),
    Alive,
}

struct Writer<'a> {
    buf: &'a mut [u8],
    n: usize,
}

impl Writer<'_> {
    fn u8(&mut self, v: u8) {
        self.buf[self.n] = v;
        self.n += 1;
    }
    fn i16(&mut self, v: i16) {
        self.buf[self.n..self.n + 2].copy_from_slice(&v.to_be_bytes());
        self.n += 2;
    }
    fn i32(&mut self, v: i32) {
        self.buf[self.n..self.n + 4].copy_from_slice(&v.to_be_bytes());
        self.n += 4;
    }
    fn f16(&mut self, v: f64, scale: f64) {
        self.i16(scaled_i16(v, scale));
    }
    fn f32(&mut self, v: f64, scale: f64) {
        self.i32(scaled_i32(v, scale));
    }
    fn bytes(&mut self, b: &[u8]) {
        self.buf[self.n..self.n + b.len()].copy_from_slice(b);
        self.n += b.len();
    }
}

fn scaled_i16(v: f64, scale: f64) -> i16 {
    let x = (v * scale).round();
    if x.is_nan() {
        0
    } else {
        x.clamp(i16::MIN as f64, i16::MAX as f64) as i16
    }
}

fn scaled_i32(v: f64, scale: f64) -> i32 {
    let x = (v * scale).round();
    if x.is_nan() {
        0
    } else {
        x.clamp(i32::MIN as f64, i32::MAX as f64) as i32
    }
}

struct Reader<'a> {
    p: &'a [u8],
    i: usize,
}

impl Reader<'_> {
    fn left(&self) -> usize {
        self.p.len() - self.i
    }
    fn u8(&mut self) -> u8 {
        let v = self.p[self.i];
        self.i += 1;
        v
    }
    fn i16(&mut self) -> i16 {
        let v = i16::from_be_bytes([self.p[self.i], self.p[self.i + 1]]);
        self.i += 2;
        v
    }
    fn i32(&mut self) -> i32 {
        let b = &self.p[self.i..self.i + 4];
        self.i += 4;
        i32::from_be_bytes([b[0], b[1], b[2], b[3]])
    }
    fn f16(&mut self, scale: f64) -> f64 {
        self.i16() as f64 / scale
    }
    fn f32(&mut self, scale: f64) -> f64 {
        self.i32() as f64 / scale
    }
}

/// Bytes of a `GET_VALUES` reply up to and including `fault_code` (command id included).
const VALUES_MIN_LEN: usize = 1 + 2 + 2 + 4 * 4 + 2 + 4 + 2 + 4 * 4 + 4 + 4 + 1;
/// Bytes of the full reply this encoder writes (through `controller_id`).
const VALUES_LEN: usize = VALUES_MIN_LEN + 4 + 1;

impl Packet {
    /// Writes the payload (command id first) into `out`; returns its length.
    pub fn encode_payload(&self, out: &mut [u8; MAX_PAYLOAD]) -> usize {
        let mut w = Writer { buf: out, n: 0 };
        match *self {
            Packet::FwVersionRequest => w.u8(id::FW_VERSION),
            Packet::FwVersion(fw) => {
                w.u8(id::FW_VERSION);
                w.u8(fw.major);
                w.u8(fw.minor);
                w.bytes(&fw.name[..fw.name_len as usize]);
                w.u8(0);
                w.bytes(&fw.uuid);
                w.u8(0); // pairing done
                w.u8(0); // test version
                w.u8(0); // hardware type: VESC
                w.u8(1); // custom config count
            }
            Packet::GetValuesRequest => w.u8(id::GET_VALUES),
            Packet::Values(v) => {
                w.u8(id::GET_VALUES);
                w.f16(v.temp_fet, 10.0);
                w.f16(v.temp_motor, 10.0);
                w.f32(v.avg_motor_current, 100.0);
                w.f32(v.avg_input_current, 100.0);
                w.f32(v.avg_id, 100.0);
                w.f32(v.avg_iq, 100.0);
                w.f16(v.duty, 1000.0);
                w.f32(v.rpm, 1.0);
                w.f16(v.input_voltage, 10.0);
                w.f32(v.amp_hours, 10000.0);
                w.f32(v.amp_hours_charged, 10000.0);
                w.f32(v.watt_hours, 10000.0);
                w.f32(v.watt_hours_charged, 10000.0);
                w.i32(v.tachometer);
                w.i32(v.tachometer_abs);
                w.u8(v.fault_code);
                w.f32(v.pid_pos, 1e6);
                w.u8(v.controller_id);
            }
            Packet::SetRpm(erpm) => {
                w.u8(id::SET_RPM);
                w.i32(erpm);
            }
            Packet::SetServoPos(pos) => {
                w.u8(id::SET_SERVO_POS);
                w.f16(pos, 1000.0);
            }
            Packet::SetCurrentBrakeMa(ma) => {
                w.u8(id::SET_CURRENT_BRAKE);
                w.i32(ma);
            }
            Packet::Alive => w.u8(id::ALIVE),
        }
        w.n
    }

    /// Writes the whole frame into `out`; returns its length.
    pub fn encode_frame(&self, out: &mut [u8]) -> Result<usize, VescError> {
        let mut payload = [0u8; MAX_PAYLOAD];
        let n = self.encode_payload(&mut payload);
        encode_frame(&payload[..n], out)
    }

    /// The whole frame as bytes (allocates: for tools and tests, not control loops).
    pub fn to_frame(&self) -> Vec<u8> {
        let mut out = [0u8; MAX_FRAME];
        let n = self.encode_frame(&mut out).unwrap_or(0);
        out[..n].to_vec()
    }

    /// Parses a payload (command id first).
    pub fn decode(p: &[u8]) -> Result<Packet, VescError> {
        let Some(&cmd) = p.first() else {
            return Err(VescError::PayloadLength(0));
        };
        let need = |need: usize| {
            if p.len() < need {
                Err(VescError::Truncated { id: cmd, len: p.len(), need })
            } else {
                Ok(())
            }
        };
        let mut r = Reader { p, i: 1 };
        match cmd {
            id::FW_VERSION if p.len() == 1 => Ok(Packet::FwVersionRequest),
            id::FW_VERSION => {
                need(3)?;
                let major = r.u8();
                let minor = r.u8();
                let rest = &p[3..];
                let name_end = rest.iter().position(|&b| b == 0).unwrap_or(rest.len());
                let mut fw = FwVersion { major, minor, ..Default::default() };
                let len = name_end.min(31);
                fw.name[..len].copy_from_slice(&rest[..len]);
                fw.name_len = len as u8;
                let after = &rest[(name_end + 1).min(rest.len())..];
                if after.len() >= 12 {
                    fw.uuid.copy_from_slice(&after[..12]);
                }
                Ok(Packet::FwVersion(fw))
            }
            id::GET_VALUES if p.len() == 1 => Ok(Packet::GetValuesRequest),
            id::GET_VALUES => {
                need(VALUES_MIN_LEN)?;
                let mut v = Values {
                    temp_fet: r.f16(10.0),
                    temp_motor: r.f16(10.0),
                    avg_motor_current: r.f32(100.0),
                    avg_input_current: r.f32(100.0),
                    avg_id: r.f32(100.0),
                    avg_iq: r.f32(100.0),
                    duty: r.f16(1000.0),
                    rpm: r.f32(1.0),
                    input_voltage: r.f16(10.0),
                    amp_hours: r.f32(10000.0),
                    amp_hours_charged: r.f32(10000.0),
                    watt_hours: r.f32(10000.0),
                    watt_hours_charged: r.f32(10000.0),
                    tachometer: r.i32(),
                    tachometer_abs: r.i32(),
                    fault_code: r.u8(),
                    ..Default::default()
                };
                if r.left() >= 4 {
                    v.pid_pos = r.f32(1e6);
                }
                if r.left() >= 1 {
                    v.controller_id = r.u8();
                }
                Ok(Packet::Values(v))
            }
            id::SET_RPM => {
                need(5)?;
                Ok(Packet::SetRpm(r.i32()))
            }
            id::SET_SERVO_POS => {
                need(3)?;
                Ok(Packet::SetServoPos(r.f16(1000.0)))
            }
            id::SET_CURRENT_BRAKE => {
                need(5)?;
                Ok(Packet::SetCurrentBrakeMa(r.i32()))
            }
            id::ALIVE => Ok(Packet::Alive),
            other => Err(VescError::UnknownCommand(other)),
        }
    }
}

const _: () = assert!(VALUES_LEN <= MAX_PAYLOAD);

/// Counters of a [`FrameDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    pub frames: u64,
    /// Bytes skipped while looking for a valid frame.
    pub garbage_bytes: u64,
    /// Candidate frames rejected for a bad CRC or end byte.
    pub bad_frames: u64,
}

/// A streaming frame decoder that resynchronizes after garbage: feed it bytes as they arrive, it calls
/// back with each valid payload, in order.
///
/// A byte that looks like a start byte but does not begin a frame with a matching CRC and end byte is
/// skipped. A header that announces more bytes than have arrived yet is waited for, unless a complete valid
/// frame already starts later in the buffer: then the header was garbage, and the valid frame is not held
/// back behind it.
pub struct FrameDecoder {
    buf: [u8; 2 * MAX_FRAME],
    start: usize,
    end: usize,
    stats: DecoderStats,
    /// The last search past an incomplete header: `(start, end)` of the buffer then. A later start byte
    /// whose frame already fit in it was found invalid then, and is not checked again (bytes only arrive at
    /// the end): without this, a stream of announced-but-invalid frames fed a byte at a time made every
    /// byte cost hundreds of CRCs, slower than a serial port delivers.
    searched: Option<(usize, usize)>,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

enum Candidate {
    Valid { header: usize, len: usize },
    Invalid,
    Incomplete,
}

/// The header and payload length a frame starting at `b[0]` announces, `Ok(None)` while its header is
/// incomplete, `Err(())` if it cannot start a frame.
fn announced(b: &[u8]) -> Result<Option<(usize, usize)>, ()> {
    let (header, len) = match b {
        [0x02, n, ..] => (2, *n as usize),
        [0x03, hi, lo, ..] => (3, ((*hi as usize) << 8) | *lo as usize),
        [0x02] | [0x03] | [0x03, _] => return Ok(None),
        _ => return Err(()),
    };
    if len == 0 || len > MAX_PAYLOAD || (header == 3 && len <= 255) {
        return Err(());
    }
    Ok(Some((header, len)))
}

fn candidate(b: &[u8]) -> Candidate {
    let (header, len) = match announced(b) {
        Ok(Some(h)) => h,
        Ok(None) => return Candidate::Incomplete,
        Err(()) => return Candidate::Invalid,
    };
    let total = header + len + 3;
    if b.len() < total {
        return Candidate::Incomplete;
    }
    let payload = &b[header..header + len];
    let crc = ((b[header + len] as u16) << 8) | b[header + len + 1] as u16;
    if b[total - 1] == 0x03 && crc16(payload) == crc {
        Candidate::Valid { header, len }
    } else {
        Candidate::Invalid
    }
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self { buf: [0; 2 * MAX_FRAME], start: 0, end: 0, stats: DecoderStats::default(), searched: None }
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes received but not yet part of a decoded frame.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Feeds `data`; calls `on_payload` for every complete valid frame, in order.
    pub fn feed(&mut self, mut data: &[u8], mut on_payload: impl FnMut(&[u8])) {
        while !data.is_empty() {
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.searched = match self.searched {
                    Some((s, e)) if s == self.start => Some((0, e - self.start)),
                    _ => None,
                };
                self.end -= self.start;
                self.start = 0;
            }
            let room = self.buf.len() - self.end;
            let take = room.min(data.len());
            self.buf[self.end..self.end + take].copy_from_slice(&data[..take]);
            self.end += take;
            data = &data[take..];
            self.process(&mut on_payload);
            if self.end - self.start == self.buf.len() {
                // Full of bytes none of which can start a frame that fits: drop the oldest.
                self.start += 1;
                self.stats.garbage_bytes += 1;
            }
        }
    }

    fn process(&mut self, on_payload: &mut impl FnMut(&[u8])) {
        loop {
            let window = &self.buf[self.start..self.end];
            let Some(s) = window.iter().position(|&b| b == 0x02 || b == 0x03) else {
                self.stats.garbage_bytes += window.len() as u64;
                self.start = self.end;
                return;
            };
            self.stats.garbage_bytes += s as u64;
            self.start += s;
            let window = &self.buf[self.start..self.end];
            match candidate(window) {
                Candidate::Valid { header, len } => {
                    on_payload(&window[header..header + len]);
                    self.stats.frames += 1;
                    self.start += header + len + 3;
                }
                Candidate::Invalid => {
                    self.stats.bad_frames += 1;
                    self.stats.garbage_bytes += 1;
                    self.start += 1;
                }
                Candidate::Incomplete => {
                    // Is there a complete valid frame further on? Then this header is garbage. A frame that
                    // already fit in the window of the last search from this start was not valid then.
                    let checked = match self.searched {
                        Some((s, e)) if s == self.start => e - s,
                        _ => 0,
                    };
                    let later = (1..window.len()).find(|&j| {
                        if !matches!(window[j], 0x02 | 0x03) {
                            return false;
                        }
                        match announced(&window[j..]) {
                            Ok(Some((header, len))) if j + header + len + 3 <= checked => false,
                            Ok(Some(_)) => matches!(candidate(&window[j..]), Candidate::Valid { .. }),
                            _ => false,
                        }
                    });
                    match later {
                        Some(j) => {
                            self.stats.bad_frames += 1;
                            self.stats.garbage_bytes += j as u64;
                            self.start += j;
                        }
                        None => {
                            self.searched = Some((self.start, self.end));
                            return;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame(p: Packet) -> Vec<u8> {
        p.to_frame()
    }

    fn decode_all(bytes: &[u8]) -> Vec<Packet> {
        let mut d = FrameDecoder::new();
        let mut got = Vec::new();
        d.feed(bytes, |p| got.push(Packet::decode(p).unwrap()));
        got
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16(b"123456789"), 0x31C3);
    }

    #[test]
    fn known_frames_byte_for_byte() {
        assert_eq!(frame(Packet::GetValuesRequest), [0x02, 0x01, 0x04, 0x40, 0x84, 0x03]);
        assert_eq!(frame(Packet::SetServoPos(0.5)), [0x02, 0x03, 0x0c, 0x01, 0xf4, 0xe9, 0xcb, 0x03]);
        assert_eq!(frame(Packet::SetRpm(3000)), [0x02, 0x05, 0x08, 0x00, 0x00, 0x0b, 0xb8, 0xf8, 0x04, 0x03]);
        assert_eq!(decode_all(&[0x02, 0x05, 0x08, 0x00, 0x00, 0x0b, 0xb8, 0xf8, 0x04, 0x03]), [Packet::SetRpm(3000)]);
    }

    #[test]
    fn long_header_above_255_bytes() {
        let payload: Vec<u8> = (0..300u32).map(|i| (i % 251) as u8).collect();
        let mut out = [0u8; MAX_FRAME];
        let n = encode_frame(&payload, &mut out).unwrap();
        assert_eq!(&out[..3], &[0x03, 0x01, 0x2c]);
        assert_eq!(n, 300 + 6);
        let mut d = FrameDecoder::new();
        let mut got = Vec::new();
        d.feed(&out[..n], |p| got.push(p.to_vec()));
        assert_eq!(got, vec![payload]);
    }

    #[test]
    fn bad_lengths_are_errors() {
        let mut out = [0u8; MAX_FRAME];
        assert_eq!(encode_frame(&[], &mut out), Err(VescError::PayloadLength(0)));
        assert_eq!(encode_frame(&[0; MAX_PAYLOAD + 1], &mut out), Err(VescError::PayloadLength(MAX_PAYLOAD + 1)));
        let mut small = [0u8; 4];
        assert!(matches!(encode_frame(&[1, 2], &mut small), Err(VescError::BufferTooSmall { need: 7, .. })));
        assert!(matches!(Packet::decode(&[id::SET_RPM, 0, 0]), Err(VescError::Truncated { id: 8, .. })));
        assert_eq!(Packet::decode(&[99]), Err(VescError::UnknownCommand(99)));
    }

    #[test]
    fn fw_version_round_trip() {
        let fw = FwVersion::new(5, 3, "FKD_SIM", [7; 12]);
        let got = decode_all(&frame(Packet::FwVersion(fw)));
        assert_eq!(got, [Packet::FwVersion(fw)]);
        if let Packet::FwVersion(f) = got[0] {
            assert_eq!(f.name(), "FKD_SIM");
        }
        assert_eq!(decode_all(&frame(Packet::FwVersionRequest)), [Packet::FwVersionRequest]);
    }

    #[test]
    fn a_bogus_long_header_does_not_hold_back_valid_frames() {
        let mut bytes = vec![0x02, 0xff, 0x11]; // announces 255 bytes that never come
        bytes.extend(frame(Packet::SetRpm(1234)));
        assert_eq!(decode_all(&bytes), [Packet::SetRpm(1234)]);
    }

    fn arb_values() -> impl Strategy<Value = Values> {
        (
            (-100i16..1000, -100i16..1000, any::<i32>(), any::<i32>(), any::<i32>(), any::<i32>()),
            (-1000i16..=1000, any::<i32>(), 0i16..700, any::<i32>(), any::<i32>(), any::<i32>(), any::<i32>()),
            (any::<i32>(), any::<i32>(), any::<u8>(), any::<i32>(), any::<u8>()),
        )
            .prop_map(|(a, b, c)| Values {
                temp_fet: a.0 as f64 / 10.0,
                temp_motor: a.1 as f64 / 10.0,
                avg_motor_current: a.2 as f64 / 100.0,
                avg_input_current: a.3 as f64 / 100.0,
                avg_id: a.4 as f64 / 100.0,
                avg_iq: a.5 as f64 / 100.0,
                duty: b.0 as f64 / 1000.0,
                rpm: b.1 as f64,
                input_voltage: b.2 as f64 / 10.0,
                amp_hours: b.3 as f64 / 10000.0,
                amp_hours_charged: b.4 as f64 / 10000.0,
                watt_hours: b.5 as f64 / 10000.0,
                watt_hours_charged: b.6 as f64 / 10000.0,
                tachometer: c.0,
                tachometer_abs: c.1,
                fault_code: c.2,
                pid_pos: c.3 as f64 / 1e6,
                controller_id: c.4,
            })
    }

    fn arb_packet() -> impl Strategy<Value = Packet> {
        prop_oneof![
            Just(Packet::FwVersionRequest),
            Just(Packet::GetValuesRequest),
            Just(Packet::Alive),
            any::<i32>().prop_map(Packet::SetRpm),
            (0i16..=1000).prop_map(|p| Packet::SetServoPos(p as f64 / 1000.0)),
            any::<i32>().prop_map(Packet::SetCurrentBrakeMa),
            arb_values().prop_map(Packet::Values),
            (any::<u8>(), any::<u8>(), "[A-Za-z0-9_]{0,20}", any::<[u8; 12]>())
                .prop_map(|(a, b, n, u)| Packet::FwVersion(FwVersion::new(a, b, &n, u))),
        ]
    }

    /// Scaled values survive the round trip only to their wire resolution; compare after one trip.
    fn same(a: &Packet, b: &Packet) -> bool {
        let mut pa = [0u8; MAX_PAYLOAD];
        let mut pb = [0u8; MAX_PAYLOAD];
        let na = a.encode_payload(&mut pa);
        let nb = b.encode_payload(&mut pb);
        pa[..na] == pb[..nb]
    }

    proptest! {
        #[test]
        fn round_trip(p in arb_packet()) {
            let got = decode_all(&frame(p));
            prop_assert_eq!(got.len(), 1);
            prop_assert!(same(&got[0], &p), "{:?} != {:?}", got[0], p);
            if let Packet::SetRpm(_) | Packet::SetCurrentBrakeMa(_) | Packet::Alive = p {
                prop_assert_eq!(got[0], p);
            }
        }

        #[test]
        fn garbage_between_frames_yields_exactly_the_frames(
            parts in proptest::collection::vec((proptest::collection::vec(any::<u8>(), 0..40), arb_packet()), 1..20),
            tail in proptest::collection::vec(any::<u8>(), 0..40),
            chunk in 1usize..64,
        ) {
            let mut stream = Vec::new();
            for (garbage, p) in &parts {
                stream.extend_from_slice(garbage);
                stream.extend(frame(*p));
            }
            stream.extend_from_slice(&tail);
            let mut d = FrameDecoder::new();
            let mut got = Vec::new();
            for c in stream.chunks(chunk) {
                d.feed(c, |p| got.push(Packet::decode(p).unwrap()));
            }
            prop_assert_eq!(got.len(), parts.len());
            for (g, (_, p)) in got.iter().zip(&parts) {
                prop_assert!(same(g, p), "{:?} != {:?}", g, p);
            }
        }
    }
}
