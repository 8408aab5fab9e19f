//! The first closed loop: `fkd-sim` and `fkd-executor` as processes, this test publishing a control queue
//! the way the updater will (1 m/s, omega = 0.5 rad/s), ground truth read back from shared memory.

use std::time::{Duration, Instant};

use fkd_common::actuation_mode::BRAKE;
use fkd_common::clock::{MonotonicClock, NS_PER_S};
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::{Actuation, Control, ControlQueue, GroundTruth, SensorSample};
use fkd_e2e::{temp_path, unique_prefix, wait_for_path, Proc};
use fkd_sim::report::fit_circle_radius;

const TAU_NS: u64 = 50_000_000;

fn queue(seq: u64, now: u64, c: Control) -> ControlQueue {
    // 10 slots (0.5 s) from the current slot boundary, as the updater publishes them.
    let t_start = now - now % TAU_NS;
    let mut q = ControlQueue { seq, t_pub_ns: now, t_start_ns: t_start, dt_ns: TAU_NS, len: 10, ..Default::default() };
    q.controls[..10].fill(c);
    q
}

#[test]
fn constant_control_drives_the_expected_circle_and_the_watchdog_stops_the_car() {
    let prefix = unique_prefix("loop");
    let link = temp_path("vesc");
    let link_s = link.to_str().unwrap().to_string();
    let sim = Proc::start("fkd-sim", &["--serial-link", &link_s, "--ipc-prefix", &prefix]);
    assert!(wait_for_path(&link, Duration::from_secs(10)), "sim did not create {link_s}:\n{}", sim.stderr());
    let mut ex = Proc::start("fkd-executor", &["--port", &link_s, "--ipc-prefix", &prefix]);

    let node = ipc::node("e2e-closed-loop", &prefix).unwrap();
    let q_pub: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE).unwrap();
    let truth_sub: Sub<GroundTruth> = Sub::new(&node, &prefix, &ipc::TRUTH).unwrap();
    let sensor_sub: Sub<SensorSample> = Sub::new(&node, &prefix, &ipc::SENSOR).unwrap();
    let act_sub: Sub<Actuation> = Sub::new(&node, &prefix, &ipc::ACTUATION).unwrap();

    let control = Control { v: 1.0, omega: 0.5 };
    let mut truth: Vec<GroundTruth> = Vec::new();
    let mut sensor: Vec<SensorSample> = Vec::new();
    let mut acts: Vec<Actuation> = Vec::new();
    let drain = |truth: &mut Vec<GroundTruth>, sensor: &mut Vec<SensorSample>, acts: &mut Vec<Actuation>| {
        while let Some(t) = truth_sub.recv().unwrap() {
            truth.push(t);
        }
        while let Some(s) = sensor_sub.recv().unwrap() {
            sensor.push(s);
        }
        while let Some(a) = act_sub.recv().unwrap() {
            acts.push(a);
        }
    };

    // Drive for 10 s, republishing every 50 ms.
    let drive_until = Instant::now() + Duration::from_secs(10);
    let mut seq = 0;
    let mut last_q = queue(0, MonotonicClock::now(), control);
    while Instant::now() < drive_until {
        last_q = queue(seq, MonotonicClock::now(), control);
        q_pub.send(&last_q).unwrap();
        seq += 1;
        drain(&mut truth, &mut sensor, &mut acts);
        std::thread::sleep(Duration::from_millis(50));
    }
    // Stop publishing; watch the car stop.
    let t_end = last_q.t_end_ns();
    let watch_until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < watch_until {
        drain(&mut truth, &mut sensor, &mut acts);
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(ex.alive(), "executor died:\n{}", ex.stderr());

    // Steady circle over the last 5 s of driving.
    let steady: Vec<&GroundTruth> =
        truth.iter().filter(|g| g.t_ns + 5 * NS_PER_S > t_end && g.t_ns + NS_PER_S / 2 < t_end).collect();
    assert!(steady.len() > 400, "only {} truth samples while driving", steady.len());
    let pts: Vec<(f64, f64)> = steady.iter().map(|g| (g.state.x, g.state.y)).collect();
    let radius = fit_circle_radius(&pts);
    let speed = steady.iter().map(|g| g.state.vx).sum::<f64>() / steady.len() as f64;
    let expected = control.v / control.omega;
    eprintln!("driven circle: radius {radius:.4} m (expected {expected:.4}), speed {speed:.4} m/s");
    assert!((radius / expected - 1.0).abs() < 0.03, "radius {radius:.4} m, expected {expected:.4} m");
    assert!((speed - control.v).abs() < 0.03, "speed {speed:.4} m/s");

    // After the queue ran out: hold for max_staleness (0.2 s), then brake; at rest well within 1 s.
    let watchdog_bound = t_end + NS_PER_S / 5 + NS_PER_S * 3 / 5;
    let after: Vec<&GroundTruth> = truth.iter().filter(|g| g.t_ns > watchdog_bound).collect();
    assert!(after.len() > 100, "truth stream stopped");
    for g in &after {
        assert!(
            g.state.vx.abs() < 0.02,
            "still moving at {:.3} m/s {:.2} s after the queue ended",
            g.state.vx,
            (g.t_ns - t_end) as f64 * 1e-9
        );
    }
    let braking: Vec<&Actuation> = acts.iter().filter(|a| a.t_deadline_ns > t_end + NS_PER_S / 4).collect();
    assert!(
        !braking.is_empty() && braking.iter().all(|a| a.mode == BRAKE),
        "the watchdog must brake after the queue ran out"
    );
    let first_brake = acts.iter().find(|a| a.t_deadline_ns > t_end && a.mode == BRAKE).unwrap();
    let hold = (first_brake.t_deadline_ns - t_end) as f64 * 1e-9;
    eprintln!("queue ended; executor braked {hold:.3} s later");
    assert!(hold <= 0.25 + 1e-9, "braked {hold:.3} s after the last slot (max_staleness 0.2 s + one period)");

    // The sensor stream: 200 Hz, stamped at measurement, delivered ~30 ms later, with noise.
    let n = sensor.len() as f64;
    let span = (sensor.last().unwrap().t_meas_ns - sensor[0].t_meas_ns) as f64 * 1e-9;
    let rate = (n - 1.0) / span;
    let mut lat: Vec<f64> = sensor.iter().map(|s| (s.t_pub_ns - s.t_meas_ns) as f64 * 1e-3).collect();
    lat.sort_by(f64::total_cmp);
    let median_us = lat[lat.len() / 2];
    eprintln!("sensor: {n} samples at {rate:.2} Hz, latency median {median_us:.0} us");
    assert!((rate - 200.0).abs() < 2.0, "sensor rate {rate:.2}");
    assert!((30_000.0..32_000.0).contains(&median_us), "sensor latency median {median_us} us");
    assert!(sensor.windows(2).all(|w| w[1].seq == w[0].seq + 1), "sensor samples lost");

    drop(ex);
    drop(sim);
}
