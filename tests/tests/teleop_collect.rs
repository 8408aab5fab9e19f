//! fkd-teleop --gamepad against a scripted joystick device, and the faster-than-real-time collection.

use std::io::Write;
use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::ipc::{self, Sub};
use fkd_common::record::{Reader, Record, SeqCount};
use fkd_common::ControlQueue;
use fkd_e2e::{bin, temp_path, unique_prefix, Proc};

fn js_event(value: i16, kind: u8, number: u8) -> [u8; 8] {
    let v = value.to_le_bytes();
    [0, 0, 0, 0, v[0], v[1], kind, number]
}

fn next_queue(sub: &Sub<ControlQueue>, want: impl Fn(&ControlQueue) -> bool) -> Option<ControlQueue> {
    let end = Instant::now() + Duration::from_secs(3);
    while Instant::now() < end {
        while let Some(q) = sub.recv().unwrap() {
            if want(&q) {
                return Some(q);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

#[test]
fn gamepad_drives_only_while_the_deadman_button_is_held() {
    let prefix = unique_prefix("pad");
    let fifo = temp_path("js0");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo with a valid C string.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let cfg = temp_path("pad.toml");
    std::fs::write(&cfg, format!("[teleop.gamepad]\ndevice = {:?}\n", fifo.to_str().unwrap())).unwrap();
    let node = ipc::node("e2e-pad", &prefix).unwrap();
    let queues: Sub<ControlQueue> = Sub::new(&node, &prefix, &ipc::QUEUE).unwrap();
    let mut tel = Proc::start("fkd-teleop", &["--gamepad", "--ipc-prefix", &prefix, "--config", cfg.to_str().unwrap()]);
    let mut pad = std::fs::OpenOptions::new().write(true).open(&fifo).expect("teleop opens the device");
    // Stick forward without the deadman button: stop.
    pad.write_all(&js_event(-32767, 0x02, 1)).unwrap();
    let q = next_queue(&queues, |_| true).expect("queues are published");
    assert_eq!(q.controls[0].v, 0.0);
    // Hold the button: full speed (v_max 2 m/s), straight.
    pad.write_all(&js_event(1, 0x01, 4)).unwrap();
    let q = next_queue(&queues, |q| q.controls[0].v > 0.0).expect("driving with the button held");
    assert!((q.controls[0].v - 2.0).abs() < 1e-9 && q.controls[0].omega == 0.0, "{:?}", q.controls[0]);
    // Release: stop at once.
    pad.write_all(&js_event(0, 0x01, 4)).unwrap();
    next_queue(&queues, |q| q.controls[0].v == 0.0).expect("stop when released");
    assert!(tel.alive(), "{}", tel.stderr());
    tel.signal(libc::SIGTERM);
    assert!(tel.wait_timeout(Duration::from_secs(3)).unwrap().success());
    let _ = std::fs::remove_file(fifo);
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn fast_collection_writes_a_complete_recording() {
    let out = temp_path("fast.fkdlog");
    let st = Command::new(bin("fkd-collect-fast"))
        .args(["--minutes", "1.5", "--seed", "3", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let mut counts = std::collections::BTreeMap::<&str, SeqCount>::new();
    let (mut vmax, mut ay_max, mut stopped) = (0.0f64, 0.0f64, 0usize);
    let mut r = Reader::open(&out).unwrap();
    assert!(r.header().writer.contains("lockstep"));
    for rec in r.by_ref() {
        counts.entry(rec.stream().name()).or_default().observe(rec.seq());
        if let Record::Truth(g) = &rec {
            vmax = vmax.max(g.state.vx);
            ay_max = ay_max.max(g.ay.abs());
            stopped += (g.state.vx.abs() < 0.05) as usize;
        }
    }
    assert!(r.cut().is_none());
    let n = |s: &str| counts.get(s).map(|c| c.written).unwrap_or(0);
    // 90 s: 200 Hz sensor and state, 20 Hz queue, actuation and telemetry, 100 Hz truth.
    assert!((17_900..=18_000).contains(&n("sensor")), "{counts:?}");
    assert!((17_900..=18_000).contains(&n("state")), "{counts:?}");
    assert!((1_790..=1_800).contains(&n("actuation")) && (1_780..=1_800).contains(&n("queue")), "{counts:?}");
    assert!((8_990..=9_000).contains(&n("truth")), "{counts:?}");
    assert!(counts.values().all(|c| c.missed == 0 && c.restarts == 0), "{counts:?}");
    assert!(vmax > 3.0 && ay_max > 5.0 && stopped > 0, "driving covers speeds and turns: vmax {vmax}, ay {ay_max}");
    let _ = std::fs::remove_file(out);
}
