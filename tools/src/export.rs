//! Export of a recording to CSV files that numpy reads without custom parsing:
//! `numpy.genfromtxt(path, delimiter=",", names=True)` (one header line, numbers only).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use fkd_common::record::{Cut, Reader, Record, RecordError, SeqCount, Stream};

pub const SENSOR_COLS: &str = "seq,t_meas_ns,t_pub_ns,x,y,theta,vx,vy,omega";
pub const TELEMETRY_COLS: &str = "seq,t_ns,src_seq,src_t_ns,rpm,duty,motor_current,input_current,input_voltage,temp_fet,temp_motor,tachometer,tachometer_abs,fault_code";
pub const STATE_COLS: &str = "seq,t_ns,t_pub_ns,src_seq,src_t_ns,x,y,theta,vx,vy,omega,flags";
pub const ACTUATION_COLS: &str =
    "seq,t_ns,t_deadline_ns,t_wake_ns,src_seq,src_t_ns,slot_t_ns,v,omega,steer,erpm,servo,brake_current,mode,serial_ok";
pub const TRUTH_COLS: &str = "seq,t_ns,x,y,theta,vx,vy,omega,steer,erpm,ax,ay,esc_mode";
pub const QUEUE_COLS: &str = "seq,t_pub_ns,src_seq,src_t_ns,t_start_ns,dt_ns,len,slot,v,omega";
pub const PLAN_COLS: &str = "seq,t_pub_ns,src_seq,src_t_ns,t_origin_ns,dt_ns,len,status,iterations,cost,solve_ns";
pub const PLAN_STEP_COLS: &str = "seq,step,v,omega,x,y,theta,vx,vy,omega_pred";

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("cannot write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
}

/// What an export found.
#[derive(Debug, Clone, Default)]
pub struct ExportSummary {
    pub counts: BTreeMap<&'static str, SeqCount>,
    pub cut: Option<Cut>,
    pub files: Vec<PathBuf>,
}

struct Csv {
    path: PathBuf,
    out: BufWriter<File>,
}

impl Csv {
    fn create(dir: &Path, name: &str, header: &str) -> Result<Self, ExportError> {
        let path = dir.join(format!("{name}.csv"));
        let f = File::create(&path).map_err(|e| ExportError::Write { path: path.clone(), reason: e.to_string() })?;
        let mut c = Csv { path, out: BufWriter::new(f) };
        c.line(format_args!("{header}"))?;
        Ok(c)
    }
    fn line(&mut self, args: std::fmt::Arguments) -> Result<(), ExportError> {
        self.out
            .write_fmt(args)
            .and_then(|_| self.out.write_all(b"\n"))
            .map_err(|e| ExportError::Write { path: self.path.clone(), reason: e.to_string() })
    }
}

/// Reads `file` and writes one CSV per stream into `dir` (created if missing). A file cut short exports
/// everything up to the cut; the summary says where it was.
pub fn export(file: &Path, dir: &Path) -> Result<ExportSummary, ExportError> {
    std::fs::create_dir_all(dir).map_err(|e| ExportError::Write { path: dir.to_path_buf(), reason: e.to_string() })?;
    let mut reader = Reader::open(file)?;
    let mut sensor = Csv::create(dir, "sensor", SENSOR_COLS)?;
    let mut telemetry = Csv::create(dir, "telemetry", TELEMETRY_COLS)?;
    let mut state = Csv::create(dir, "state", STATE_COLS)?;
    let mut actuation = Csv::create(dir, "actuation", ACTUATION_COLS)?;
    let mut truth = Csv::create(dir, "truth", TRUTH_COLS)?;
    let mut queue = Csv::create(dir, "queue", QUEUE_COLS)?;
    let mut plan = Csv::create(dir, "plan", PLAN_COLS)?;
    let mut plan_steps = Csv::create(dir, "plan_steps", PLAN_STEP_COLS)?;
    let mut summary = ExportSummary::default();
    for s in Stream::ALL {
        summary.counts.insert(s.name(), SeqCount::default());
    }
    for rec in reader.by_ref() {
        summary.counts.get_mut(rec.stream().name()).expect("every stream").observe(rec.seq());
        match &rec {
            Record::Sensor(m) => {
                let s = &m.state;
                sensor.line(format_args!(
                    "{},{},{},{},{},{},{},{},{}",
                    m.seq, m.t_meas_ns, m.t_pub_ns, s.x, s.y, s.theta, s.vx, s.vy, s.omega
                ))?
            }
            Record::Telemetry(m) => telemetry.line(format_args!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                m.seq,
                m.t_ns,
                m.src_seq,
                m.src_t_ns,
                m.rpm,
                m.duty,
                m.motor_current,
                m.input_current,
                m.input_voltage,
                m.temp_fet,
                m.temp_motor,
                m.tachometer,
                m.tachometer_abs,
                m.fault_code
            ))?,
            Record::State(m) => {
                let s = &m.state;
                state.line(format_args!(
                    "{},{},{},{},{},{},{},{},{},{},{},{}",
                    m.seq, m.t_ns, m.t_pub_ns, m.src_seq, m.src_t_ns, s.x, s.y, s.theta, s.vx, s.vy, s.omega, m.flags
                ))?
            }
            Record::Actuation(m) => actuation.line(format_args!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                m.seq,
                m.t_ns,
                m.t_deadline_ns,
                m.t_wake_ns,
                m.src_seq,
                m.src_t_ns,
                m.slot_t_ns,
                m.control.v,
                m.control.omega,
                m.steer,
                m.erpm,
                m.servo,
                m.brake_current,
                m.mode,
                m.serial_ok
            ))?,
            Record::Truth(m) => {
                let s = &m.state;
                truth.line(format_args!(
                    "{},{},{},{},{},{},{},{},{},{},{},{},{}",
                    m.seq, m.t_ns, s.x, s.y, s.theta, s.vx, s.vy, s.omega, m.steer, m.erpm, m.ax, m.ay, m.esc_mode
                ))?
            }
            Record::Queue(q) => {
                for i in 0..(q.len as usize).min(q.controls.len()) {
                    let c = q.controls[i];
                    queue.line(format_args!(
                        "{},{},{},{},{},{},{},{},{},{}",
                        q.seq, q.t_pub_ns, q.src_seq, q.src_t_ns, q.t_start_ns, q.dt_ns, q.len, i, c.v, c.omega
                    ))?;
                }
            }
            Record::Plan(p) => {
                plan.line(format_args!(
                    "{},{},{},{},{},{},{},{},{},{},{}",
                    p.seq,
                    p.t_pub_ns,
                    p.src_seq,
                    p.src_t_ns,
                    p.t_origin_ns,
                    p.dt_ns,
                    p.len,
                    p.status,
                    p.iterations,
                    p.cost,
                    p.solve_ns
                ))?;
                for i in 0..(p.len as usize).min(p.controls.len()) {
                    let (c, s) = (p.controls[i], p.predicted[i]);
                    plan_steps.line(format_args!(
                        "{},{},{},{},{},{},{},{},{},{}",
                        p.seq, i, c.v, c.omega, s.x, s.y, s.theta, s.vx, s.vy, s.omega
                    ))?;
                }
            }
        }
    }
    summary.cut = reader.cut().cloned();
    for c in [sensor, telemetry, state, actuation, truth, queue, plan, plan_steps] {
        let Csv { path, mut out } = c;
        out.flush().map_err(|e| ExportError::Write { path: path.clone(), reason: e.to_string() })?;
        summary.files.push(path);
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::record::{Header, Writer, FORMAT_VERSION};
    use fkd_common::{Actuation, SensorSample, State};

    #[test]
    fn export_writes_numeric_csv_with_headers_and_counts_gaps() {
        let dir = std::env::temp_dir().join(format!("fkd_export_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("run.fkdlog");
        let h = Header {
            format_version: FORMAT_VERSION,
            start_t_ns: 0,
            start_unix_s: 0.0,
            writer: "t".into(),
            prefix: "p".into(),
            config_toml: String::new(),
        };
        let mut w = Writer::create(&file, &h).unwrap();
        for seq in [0u64, 1, 2, 4] {
            let s = SensorSample {
                seq,
                t_meas_ns: seq * 5,
                t_pub_ns: seq * 5 + 30,
                state: State { x: 0.5, ..Default::default() },
            };
            w.write(Stream::Sensor, &s).unwrap();
        }
        w.write(Stream::Actuation, &Actuation { seq: 0, erpm: 5536.0, ..Default::default() }).unwrap();
        w.flush().unwrap();
        drop(w);
        let out = dir.join("csv");
        let s = export(&file, &out).unwrap();
        assert_eq!((s.counts["sensor"].written, s.counts["sensor"].missed), (4, 1));
        let text = std::fs::read_to_string(out.join("sensor.csv")).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], SENSOR_COLS);
        assert_eq!(lines.len(), 5);
        assert_eq!(lines[4], "4,20,50,0.5,0,0,0,0,0");
        for l in &lines[1..] {
            assert_eq!(l.split(',').count(), SENSOR_COLS.split(',').count());
            assert!(l.split(',').all(|f| f.parse::<f64>().is_ok()), "{l}");
        }
        let act = std::fs::read_to_string(out.join("actuation.csv")).unwrap();
        assert_eq!(act.lines().nth(1).unwrap().split(',').count(), ACTUATION_COLS.split(',').count());
        let _ = std::fs::remove_dir_all(dir);
    }
}
