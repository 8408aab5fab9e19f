//! `fkd-sim`: the simulated car, in real time. It stands where the real car stands: a VESC on a serial
//! port (a pseudo-terminal, linked at `--serial-link`) and a pose stream on the sensor service.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{ns_to_s, Clock, MonotonicClock, NS_PER_S};
use fkd_common::ipc::{self, Pub};
use fkd_common::{GroundTruth, SensorSample};
use fkd_sim::pty::PtyLink;
use fkd_sim::world::SimWorld;
use fkd_sim::SimParams;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-sim",
    version,
    about = "Simulated F1TENTH car: VESC protocol on a pseudo-terminal, pose stream with latency and noise, ground truth",
    long_about = "Simulated F1TENTH car. It opens a pseudo-terminal that speaks the VESC UART protocol (point the \
executor at --serial-link as if it were /dev/ttyACM0), publishes pose + body-twist measurements on the \
<prefix>/sensor service the way a tracking camera driver would (stamped at measurement, delivered after the \
configured latency, with noise), and publishes ground truth on <prefix>/truth (evaluation only). \
Vehicle parameters come from [sim] of config/default.toml, overridden by --config files. \
Fault injection (scripts/chaos): SIGUSR1 pauses the sensor stream (the samples measured meanwhile are lost, as in \
a tracking-camera dropout; the plant, the VESC and the ground truth go on), SIGUSR2 resumes it; SIGHUP unplugs \
the serial link (the pty is closed and its symlink removed, as when the USB cable comes out: the VESC sees no \
command and runs into its timeout) and the next SIGHUP plugs it back in (a new pty behind the same symlink)."
)]
struct Args {
    /// Create a symlink at PATH to the pseudo-terminal (e.g. /tmp/fkd-vesc), replacing a stale link.
    #[arg(long, value_name = "PATH")]
    serial_link: Option<PathBuf>,
    /// Append ground truth at [sim].truth_hz as CSV: t,x,y,theta,vx,vy,omega,steer,erpm
    /// (t in seconds of CLOCK_MONOTONIC, the clock of every message; the header goes into an empty file).
    #[arg(long, value_name = "FILE")]
    truth_csv: Option<PathBuf>,
    #[command(flatten)]
    sys: SystemArgs,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Print the plant's steady-circle physics figures (radius vs. speed, peak acceleration) and exit.
    #[arg(long)]
    physics_report: bool,
}

fn main() {
    exit_on_error("fkd-sim", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let params = SimParams::from_config(&cfg)?;
    if args.physics_report {
        print!("{}", fkd_sim::report::physics_report(&params));
        return Ok(());
    }

    let stop = shutdown_flag()?;
    // Fault injection: SIGUSR1 pauses the sensor stream, SIGUSR2 resumes it (each sets its flag; the loop
    // takes them, the pause first, so a pause and a resume that both arrived within one tick end resumed).
    let pause_req = Arc::new(AtomicBool::new(false));
    let resume_req = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, Arc::clone(&pause_req))?;
    signal_hook::flag::register(signal_hook::consts::SIGUSR2, Arc::clone(&resume_req))?;
    let unplug_req = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&unplug_req))?;
    let mut sensor_paused = false;
    let mut withheld = 0u64;

    let mut pty = Some(PtyLink::open(args.serial_link.as_deref())?);
    let node = ipc::node("fkd-sim", &prefix)?;
    let sensor_pub: Pub<SensorSample> = Pub::new(&node, &prefix, &ipc::SENSOR)?;
    let truth_pub: Pub<GroundTruth> = Pub::new(&node, &prefix, &ipc::TRUTH)?;
    let mut csv = match &args.truth_csv {
        Some(path) => {
            // Appended to, so a simulator restarted by the supervisor keeps the truth recorded before.
            let f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|e| format!("cannot open --truth-csv {}: {e}", path.display()))?;
            let empty = f.metadata().map(|m| m.len() == 0).unwrap_or(true);
            let mut w = std::io::BufWriter::new(f);
            if empty {
                writeln!(w, "t,x,y,theta,vx,vy,omega,steer,erpm")?;
            }
            Some(w)
        }
        None => None,
    };

    let clock = MonotonicClock;
    let start = clock.now_ns();
    let mut world = SimWorld::new(&params, start);
    eprintln!(
        "fkd-sim: VESC on {}{}; services {}/sensor, {}/truth; physics {} Hz, sensor {} Hz, latency {} ms",
        pty.as_ref().map(|p| p.slave_path()).unwrap_or_default(),
        args.serial_link.as_ref().map(|l| format!(" (linked at {})", l.display())).unwrap_or_default(),
        prefix,
        prefix,
        params.physics_hz,
        params.sensor_hz,
        params.sensor_latency_s * 1e3
    );

    let end = args.duration.map(|d| start + (d * NS_PER_S as f64) as u64);
    let tick_ns = world.step_ns();
    let mut deadline = start;
    let mut rx = [0u8; 4096];
    let mut errors = 0u64;
    let mut stalls = 0u64;
    let mut last_flush = start;
    while !stop.load(Ordering::Relaxed) {
        deadline += tick_ns;
        clock.sleep_until(deadline);
        let now = clock.now_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        if now > deadline + 50 * tick_ns {
            // The process was stalled (VM hiccup, debugger): do not replay the lost time in a burst.
            stalls += 1;
            deadline = now;
            world.skip_to(now);
        }

        if unplug_req.swap(false, Ordering::Relaxed) {
            if pty.take().is_some() {
                eprintln!("fkd-sim: SIGHUP: serial link unplugged (SIGHUP plugs it back in)");
            } else {
                match PtyLink::open(args.serial_link.as_deref()) {
                    Ok(p) => {
                        eprintln!("fkd-sim: SIGHUP: serial link plugged back in: {}", p.slave_path());
                        pty = Some(p);
                    }
                    Err(e) => eprintln!("fkd-sim: SIGHUP: cannot plug the serial link back in: {e}"),
                }
            }
        }
        // Serial: everything the client wrote since the last tick.
        while let Some(pty) = pty.as_mut() {
            match pty.read(&mut rx) {
                Ok(0) => break,
                Ok(n) => {
                    let mut reply_err = None;
                    world.on_serial(&rx[..n], now, &mut |frame| {
                        if let Err(e) = pty.write(frame) {
                            reply_err = Some(e);
                        }
                    });
                    if let Some(e) = reply_err {
                        errors += 1;
                        if errors < 5 {
                            eprintln!("fkd-sim: warning: serial write failed: {e}");
                        }
                    }
                }
                Err(e) => {
                    errors += 1;
                    if errors < 5 {
                        eprintln!("fkd-sim: warning: serial read failed: {e}");
                    }
                    break;
                }
            }
        }

        let mut pub_err = None;
        world.advance_to(now, &mut |truth| {
            if let Err(e) = truth_pub.send(truth) {
                pub_err = Some(e);
            }
            if let Some(w) = csv.as_mut() {
                let s = &truth.state;
                let _ = writeln!(
                    w,
                    "{:.6},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.0}",
                    ns_to_s(truth.t_ns),
                    s.x,
                    s.y,
                    s.theta,
                    s.vx,
                    s.vy,
                    s.omega,
                    truth.steer,
                    truth.erpm
                );
            }
        });
        if pause_req.swap(false, Ordering::Relaxed) && !sensor_paused {
            sensor_paused = true;
            withheld = 0;
            eprintln!("fkd-sim: SIGUSR1: sensor stream paused (SIGUSR2 resumes it)");
        }
        if resume_req.swap(false, Ordering::Relaxed) && sensor_paused {
            sensor_paused = false;
            eprintln!("fkd-sim: SIGUSR2: sensor stream resumed; {withheld} samples were not published");
        }
        while let Some(sample) = world.pop_sensor(now) {
            if sensor_paused {
                withheld += 1;
            } else if let Err(e) = sensor_pub.send(&sample) {
                pub_err = Some(e);
            }
        }
        if let Some(e) = pub_err {
            errors += 1;
            if errors < 5 {
                eprintln!("fkd-sim: warning: {e}");
            }
        }
        if now - last_flush > NS_PER_S / 2 {
            if let Some(w) = csv.as_mut() {
                let _ = w.flush();
            }
            last_flush = now;
        }
    }
    if let Some(w) = csv.as_mut() {
        w.flush()?;
    }
    let s = world.emu.stats();
    let d = world.emu.decoder_stats();
    eprintln!(
        "fkd-sim: stopped after {:.1} s: {} commands, {} replies, {} command timeouts, {} rejected, {} garbage bytes, {} stalls, {} errors",
        ns_to_s(clock.now_ns() - start),
        s.commands,
        s.replies,
        s.timeouts,
        s.rejected,
        d.garbage_bytes,
        stalls,
        errors
    );
    Ok(())
}
