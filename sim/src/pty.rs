//! The simulated car's serial port: a pseudo-terminal whose slave end stands where `/dev/ttyACM0` would,
//! reached through a symlink.

use std::io;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use serialport::{SerialPort, TTYPort};

#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Open(String),
    #[error("refusing to replace {0}: it exists and is not a symlink")]
    NotASymlink(PathBuf),
    #[error("cannot create symlink {link} -> {target}: {reason}")]
    Link { link: PathBuf, target: String, reason: String },
}

/// The master end of a pty, non-blocking, plus the symlink to its slave end.
pub struct PtyLink {
    master: TTYPort,
    /// Kept open so the master never sees a hang-up while no client has the port open.
    _slave: TTYPort,
    slave_path: String,
    link: Option<PathBuf>,
}

impl PtyLink {
    /// Opens a pty; when `link` is given, points a symlink there at the slave end (replacing a stale link).
    pub fn open(link: Option<&Path>) -> Result<Self, PtyError> {
        let (master, slave) = TTYPort::pair().map_err(|e| PtyError::Open(e.to_string()))?;
        let slave_path = slave.name().ok_or_else(|| PtyError::Open("the slave end has no name".into()))?;
        // SAFETY: fcntl on a file descriptor we own.
        unsafe {
            let fd = master.as_raw_fd();
            let flags = libc::fcntl(fd, libc::F_GETFL);
            libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK);
        }
        let mut me = Self { master, _slave: slave, slave_path, link: None };
        if let Some(link) = link {
            match std::fs::symlink_metadata(link) {
                Ok(m) if m.file_type().is_symlink() => {
                    let _ = std::fs::remove_file(link);
                }
                Ok(_) => return Err(PtyError::NotASymlink(link.to_path_buf())),
                Err(_) => {}
            }
            std::os::unix::fs::symlink(&me.slave_path, link).map_err(|e| PtyError::Link {
                link: link.to_path_buf(),
                target: me.slave_path.clone(),
                reason: e.to_string(),
            })?;
            me.link = Some(link.to_path_buf());
        }
        Ok(me)
    }

    /// The slave device path (`/dev/pts/N`).
    pub fn slave_path(&self) -> &str {
        &self.slave_path
    }

    /// Reads what is available without blocking; `Ok(0)` when nothing is.
    pub fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        // SAFETY: read into a buffer we own from a descriptor we own.
        let n = unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n >= 0 {
            return Ok(n as usize);
        }
        let e = io::Error::last_os_error();
        match e.kind() {
            io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
            _ => Err(e),
        }
    }

    /// Writes all of `data` (dropping it if the client is not reading and the buffer is full).
    pub fn write(&mut self, data: &[u8]) -> io::Result<()> {
        let mut off = 0;
        while off < data.len() {
            // SAFETY: write from a buffer we own to a descriptor we own.
            let n = unsafe { libc::write(self.master.as_raw_fd(), data[off..].as_ptr().cast(), data.len() - off) };
            if n < 0 {
                let e = io::Error::last_os_error();
                return match e.kind() {
                    io::ErrorKind::WouldBlock => Ok(()),
                    io::ErrorKind::Interrupted => continue,
                    _ => Err(e),
                };
            }
            off += n as usize;
        }
        Ok(())
    }
}

impl Drop for PtyLink {
    fn drop(&mut self) {
        if let Some(link) = &self.link {
            if std::fs::read_link(link).map(|t| t == Path::new(&self.slave_path)).unwrap_or(false) {
                let _ = std::fs::remove_file(link);
            }
        }
        let _ = self.master.clear(serialport::ClearBuffer::All);
    }
}
