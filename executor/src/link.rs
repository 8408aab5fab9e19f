//! The VESC side behind a trait: the serial implementation (with reopen and backoff) and a mock for tests.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::time::Duration;

use fkd_common::clock::s_to_ns;
use serialport::SerialPort;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LinkError {
    #[error("serial port {port} is not open (braking; reopening with backoff)")]
    NotOpen { port: String },
    #[error("serial port {port}: {reason}")]
    Io { port: String, reason: String },
}

/// A byte link to the VESC.
pub trait VescLink {
    /// Gives the link a chance to (re)open at `now_ns`. Returns a line to log when something changed.
    fn maintain(&mut self, now_ns: u64) -> Option<String>;
    /// Writes all of `bytes`.
    fn write_all(&mut self, bytes: &[u8], now_ns: u64) -> Result<(), LinkError>;
    /// Reads what has arrived, without blocking; `Ok(0)` when nothing has.
    fn read(&mut self, buf: &mut [u8], now_ns: u64) -> Result<usize, LinkError>;
    fn is_open(&self) -> bool;
}

/// A serial port (a VESC on `/dev/ttyACM0`, or the simulator's pty) that survives being unplugged: on any
/// error it closes, and reopens with exponential backoff.
pub struct SerialLink {
    path: String,
    baud: u32,
    port: Option<Box<dyn SerialPort>>,
    next_try_ns: u64,
    backoff_ns: u64,
    min_backoff_ns: u64,
    max_backoff_ns: u64,
    last_error: Option<String>,
}

impl SerialLink {
    pub fn new(path: &str, baud: u32, reconnect_min_s: f64, reconnect_max_s: f64) -> Self {
        let min = s_to_ns(reconnect_min_s).max(1);
        Self {
            path: path.to_string(),
            baud,
            port: None,
            next_try_ns: 0,
            backoff_ns: min,
            min_backoff_ns: min,
            max_backoff_ns: s_to_ns(reconnect_max_s).max(min),
            last_error: None,
        }
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    fn lost(&mut self, now_ns: u64, reason: String) -> LinkError {
        self.port = None;
        self.backoff_ns = self.min_backoff_ns;
        self.next_try_ns = now_ns + self.backoff_ns;
        self.last_error = Some(reason.clone());
        LinkError::Io { port: self.path.clone(), reason }
    }
}

impl VescLink for SerialLink {
    fn maintain(&mut self, now_ns: u64) -> Option<String> {
        if self.port.is_some() || now_ns < self.next_try_ns {
            return None;
        }
        match serialport::new(&self.path, self.baud).timeout(Duration::from_millis(10)).open() {
            Ok(p) => {
                let _ = p.clear(serialport::ClearBuffer::Input);
                self.port = Some(p);
                self.backoff_ns = self.min_backoff_ns;
                self.last_error = None;
                Some(format!("serial port {} open at {} baud", self.path, self.baud))
            }
            Err(e) => {
                let reason = e.to_string();
                let msg = (self.last_error.as_deref() != Some(reason.as_str())).then(|| {
                    format!(
                        "cannot open serial port {}: {reason}; braking, retrying every {:.1} s at most",
                        self.path,
                        self.max_backoff_ns as f64 * 1e-9
                    )
                });
                self.last_error = Some(reason);
                self.next_try_ns = now_ns + self.backoff_ns;
                self.backoff_ns = (self.backoff_ns * 2).min(self.max_backoff_ns);
                msg
            }
        }
    }

    fn write_all(&mut self, bytes: &[u8], now_ns: u64) -> Result<(), LinkError> {
        let Some(port) = self.port.as_mut() else {
            return Err(LinkError::NotOpen { port: self.path.clone() });
        };
        match port.write_all(bytes).and_then(|_| port.flush()) {
            Ok(()) => Ok(()),
            Err(e) => Err(self.lost(now_ns, format!("write failed: {e}"))),
        }
    }

    fn read(&mut self, buf: &mut [u8], now_ns: u64) -> Result<usize, LinkError> {
        let Some(port) = self.port.as_mut() else {
            return Ok(0);
        };
        let available = match port.bytes_to_read() {
            Ok(n) => n as usize,
            Err(e) => return Err(self.lost(now_ns, format!("cannot poll: {e}"))),
        };
        if available == 0 {
            return Ok(0);
        }
        let want = available.min(buf.len());
        match port.read(&mut buf[..want]) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(0),
            Err(e) => Err(self.lost(now_ns, format!("read failed: {e}"))),
        }
    }

    fn is_open(&self) -> bool {
        self.port.is_some()
    }
}

/// A link for tests: records what was written, serves scripted bytes, and can be made to fail.
#[derive(Debug, Default)]
pub struct MockLink {
    pub written: Vec<u8>,
    pub to_read: VecDeque<u8>,
    pub open: bool,
    /// While true, every write fails (an unplugged cable).
    pub fail_writes: bool,
    pub open_attempts: u32,
}

impl MockLink {
    pub fn new() -> Self {
        Self { open: true, ..Default::default() }
    }
}

impl VescLink for MockLink {
    fn maintain(&mut self, _now_ns: u64) -> Option<String> {
        if !self.open && !self.fail_writes {
            self.open_attempts += 1;
            self.open = true;
            return Some("mock reopened".into());
        }
        None
    }

    fn write_all(&mut self, bytes: &[u8], _now_ns: u64) -> Result<(), LinkError> {
        if self.fail_writes {
            self.open = false;
            return Err(LinkError::Io { port: "mock".into(), reason: "unplugged".into() });
        }
        if !self.open {
            return Err(LinkError::NotOpen { port: "mock".into() });
        }
        self.written.extend_from_slice(bytes);
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], _now_ns: u64) -> Result<usize, LinkError> {
        let n = buf.len().min(self.to_read.len());
        for b in buf.iter_mut().take(n) {
            *b = self.to_read.pop_front().unwrap_or(0);
        }
        Ok(n)
    }

    fn is_open(&self) -> bool {
        self.open
    }
}
