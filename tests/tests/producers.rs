//! One producer at a time on the executor's `queue` (fkd_common::producer), end to end: a second publisher
//! is ignored and named in the executor's log while the followed one lives, takes over once it falls
//! silent, and an operator's queues (fkd-const-control, like fkd-teleop) take over at once.

use std::time::{Duration, Instant};

use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::{actuation_mode, queue_source, Actuation, Control, ControlQueue};
use fkd_e2e::{temp_path, unique_prefix, Proc};

const MS: u64 = 1_000_000;

fn now_ns() -> u64 {
    fkd_common::clock::Clock::now_ns(&fkd_common::clock::MonotonicClock)
}

/// A queue of 20 slots of `v`, starting two slots before now: it covers the deadline of an executor
/// period that woke late and finds a queue published after its deadline (a queue starting at the slot
/// boundary after that deadline is HELD there, not driven: seen once on a loaded machine).
fn queue(seq: u64, v: f64, source: u32) -> ControlQueue {
    let t = now_ns();
    let mut q = ControlQueue {
        seq,
        t_pub_ns: t,
        t_start_ns: t - t % (50 * MS) - 100 * MS,
        dt_ns: 50 * MS,
        len: 20,
        source,
        ..Default::default()
    };
    q.controls[..20].fill(Control { v, omega: 0.0 });
    q
}

/// Runs `publish` every 10 ms for `dur`, then returns the actuations seen meanwhile.
fn drive(acts: &Sub<Actuation>, dur: Duration, mut publish: impl FnMut(u64)) -> Vec<Actuation> {
    let (end, mut out, mut k) = (Instant::now() + dur, Vec::new(), 0);
    while Instant::now() < end {
        publish(k);
        k += 1;
        while let Some(a) = acts.recv().unwrap() {
            out.push(a);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    out
}

#[test]
fn the_executor_follows_one_producer_and_an_operator_takes_over() {
    let prefix = unique_prefix("producers");
    let port = temp_path("no_vesc"); // no VESC: the executor still decides and publishes every period
    let node = ipc::node("e2e-producers", &prefix).unwrap();
    let acts: Sub<Actuation> = Sub::new(&node, &prefix, &ipc::ACTUATION).unwrap();
    let ours: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE).unwrap();
    let other: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE).unwrap();
    let ex = Proc::start("fkd-executor", &["--port", port.to_str().unwrap(), "--ipc-prefix", &prefix]);
    assert!(ex.wait_for_stderr(Duration::from_secs(10), |l| l.contains("driving")), "{}", ex.stderr());

    // Ours first, then both: the executor keeps driving ours (seq 1..) and ignores the other (seq 1000..).
    drive(&acts, Duration::from_millis(500), |k| ours.send(&queue(1 + k, 1.0, queue_source::AUTONOMY)).unwrap());
    let both = drive(&acts, Duration::from_millis(800), |k| {
        ours.send(&queue(1000 + k, 1.0, queue_source::AUTONOMY)).unwrap();
        other.send(&queue(1_000_000 + k, 3.0, queue_source::AUTONOMY)).unwrap();
    });
    assert!(both.len() >= 10, "{} actuations in 0.8 s", both.len());
    for a in &both {
        assert_eq!(a.mode, actuation_mode::DRIVE, "{a:?}");
        assert!(a.src_seq < 1_000_000, "the executor drove the other producer's queue: {a:?}");
    }
    assert!(ex.wait_for_stderr(Duration::from_secs(2), |l| l.contains("IGNORING control queues of e2e-producers")));

    // Ours falls silent: after max_queue_age (0.3 s) the other one drives.
    let after = drive(&acts, Duration::from_millis(800), |k| {
        other.send(&queue(2_000_000 + k, 3.0, queue_source::AUTONOMY)).unwrap()
    });
    assert!(after.iter().any(|a| a.src_seq >= 2_000_000 && a.handovers == 1), "{:?}", after.last());
    assert!(ex.stderr().contains("fell silent"), "{}", ex.stderr());

    // An operator (fkd-const-control publishes OPERATOR queues) takes over at once, though `other` lives.
    let mut op = Proc::start("fkd-const-control", &["--v", "0.5", "--duration", "1.0", "--ipc-prefix", &prefix]);
    let with_op = drive(&acts, Duration::from_millis(900), |k| {
        other.send(&queue(3_000_000 + k, 3.0, queue_source::AUTONOMY)).unwrap()
    });
    let operated: Vec<&Actuation> = with_op.iter().filter(|a| a.source == queue_source::OPERATOR as u8).collect();
    assert!(operated.len() >= 5, "the operator never drove: {:?}", with_op.last());
    assert!(operated.iter().all(|a| a.src_seq < 3_000_000));
    assert!(ex.stderr().contains("(operator) TAKES OVER from e2e-producers"), "{}", ex.stderr());
    assert!(op.wait_timeout(Duration::from_secs(5)).is_some_and(|s| s.success()));
}
