//! Message types exchanged over iceoryx2 shared memory.
//!
//! Every type is `#[repr(C)]`, `Copy`, holds no pointer, and carries an explicit `type_name` so that a
//! subscriber written in another language (C, C++, Python ctypes) can open the same service. Layouts are
//! pinned by tests at the bottom of this file: changing a field is a protocol change.
//!
//! Conventions (DESIGN.md "Time, frames, units"):
//! - every time is `CLOCK_MONOTONIC` in nanoseconds (`u64`), see [`crate::clock`];
//! - every message has its own `seq` (per publisher, starting at 0, +1 per message) and the time it is valid
//!   for, plus the `src_seq` / `src_t_ns` of the input it was computed from (provenance): `src_t_ns` is always
//!   the *publish* time of that input, so `t_pub_ns - src_t_ns` is the latency of one hop;
//! - REP-103 frames and SI units: state `(x, y, theta, vx, vy, omega)` with `vx, vy` in the body frame,
//!   control `(v, omega)`.

use bincode::{Decode, Encode};
use iceoryx2::prelude::ZeroCopySend;

/// The largest number of control steps a plan or queue can carry (5 s at tau = 0.05 s).
pub const MAX_STEPS: usize = 100;

/// Index names of the state vector `(x, y, theta, vx, vy, omega)`.
pub const STATE_DIM: usize = 6;
/// Index names of the control vector `(v, omega)`.
pub const CONTROL_DIM: usize = 2;

/// A pose and body twist of the car: `x, y` [m] in the world frame, `theta` [rad] counter-clockwise,
/// `vx, vy` [m/s] in the body frame (x forward, y left), `omega` [rad/s].
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::State")]
#[repr(C)]
pub struct State {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub vx: f64,
    pub vy: f64,
    pub omega: f64,
}

impl State {
    pub fn to_array(&self) -> [f64; STATE_DIM] {
        [self.x, self.y, self.theta, self.vx, self.vy, self.omega]
    }
    pub fn from_array(a: [f64; STATE_DIM]) -> Self {
        Self { x: a[0], y: a[1], theta: a[2], vx: a[3], vy: a[4], omega: a[5] }
    }
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// A control: commanded forward speed `v` [m/s] and commanded angular velocity `omega` [rad/s].
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::Control")]
#[repr(C)]
pub struct Control {
    pub v: f64,
    pub omega: f64,
}

impl Control {
    pub fn is_finite(&self) -> bool {
        self.v.is_finite() && self.omega.is_finite()
    }
}

/// One measurement of the car's pose and body twist, as a tracking camera or motion-capture driver
/// publishes it. `t_meas_ns` is when it was measured; `t_pub_ns` when it was published (later by the
/// sensor latency epsilon).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::SensorSample")]
#[repr(C)]
pub struct SensorSample {
    pub seq: u64,
    pub t_meas_ns: u64,
    pub t_pub_ns: u64,
    pub state: State,
}

/// VESC telemetry decoded from a `GET_VALUES` reply.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::VescTelemetry")]
#[repr(C)]
pub struct VescTelemetry {
    pub seq: u64,
    /// When the reply was received.
    pub t_ns: u64,
    /// Provenance: sequence number and send time of the `GET_VALUES` request this answers (the executor's
    /// actuation `seq` of the period it was sent in).
    pub src_seq: u64,
    pub src_t_ns: u64,
    pub rpm: f64,
    pub duty: f64,
    pub motor_current: f64,
    pub input_current: f64,
    pub input_voltage: f64,
    pub temp_fet: f64,
    pub temp_motor: f64,
    pub tachometer: i32,
    pub tachometer_abs: i32,
    pub fault_code: u8,
    pub _pad: [u8; 7],
}

/// Flags of a [`StateEstimate`].
pub mod estimate_flags {
    /// The estimate is derived from a measurement newer than the staleness bound.
    pub const VALID: u32 = 1;
    /// The sensor stream stopped: this estimate must not be used as fresh.
    pub const STALE: u32 = 2;
}

/// The state estimator's output: the state at `t_ns` (the measurement time, not the publish time).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::StateEstimate")]
#[repr(C)]
pub struct StateEstimate {
    pub seq: u64,
    /// The time the state is valid for (the measurement time).
    pub t_ns: u64,
    pub t_pub_ns: u64,
    /// Provenance: the sensor sample it was computed from.
    pub src_seq: u64,
    pub src_t_ns: u64,
    pub state: State,
    pub flags: u32,
    pub _pad: u32,
}

/// Status of a [`ControlPlan`].
pub mod plan_status {
    pub const CONVERGED: u32 = 0;
    pub const MAX_ITERATIONS: u32 = 1;
    pub const FAILED: u32 = 2;
    /// The task is done (goal reached at rest, or the laps driven): the plan holds the car at rest.
    pub const DONE: u32 = 3;
}

/// The optimizer's output: controls from the origin state xi, the states the model predicts for them, and
/// the solve statistics.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("fkd::ControlPlan")]
#[repr(C)]
pub struct ControlPlan {
    pub seq: u64,
    pub t_pub_ns: u64,
    /// Provenance: the state estimate xi the plan starts from (its `seq` and publish time).
    pub src_seq: u64,
    pub src_t_ns: u64,
    /// t(xi): the time the origin state is valid for (its measurement time).
    pub t_origin_ns: u64,
    /// Control step tau.
    pub dt_ns: u64,
    /// Number of valid entries in `controls` and `predicted`.
    pub len: u32,
    pub status: u32,
    pub iterations: u32,
    pub _pad: u32,
    pub cost: f64,
    pub solve_ns: u64,
    /// `controls[i]` is applied over `[t_origin + i*dt, t_origin + (i+1)*dt)`.
    pub controls: [Control; MAX_STEPS],
    /// `predicted[i]` is the predicted state at `t_origin + (i+1)*dt`.
    pub predicted: [State; MAX_STEPS],
}

impl Default for ControlPlan {
    fn default() -> Self {
        Self {
            seq: 0,
            t_pub_ns: 0,
            src_seq: 0,
            src_t_ns: 0,
            t_origin_ns: 0,
            dt_ns: 0,
            len: 0,
            status: 0,
            iterations: 0,
            _pad: 0,
            cost: 0.0,
            solve_ns: 0,
            controls: [Control::default(); MAX_STEPS],
            predicted: [State::default(); MAX_STEPS],
        }
    }
}

/// The updater's output, the executor's input: controls with absolute slot times. Slot `i` covers
/// `[t_start_ns + i*dt_ns, t_start_ns + (i+1)*dt_ns)`. A new queue replaces the previous one whole.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("fkd::ControlQueue")]
#[repr(C)]
pub struct ControlQueue {
    pub seq: u64,
    pub t_pub_ns: u64,
    /// Provenance: the plan it was made from (its `seq` and publish time).
    pub src_seq: u64,
    pub src_t_ns: u64,
    pub t_start_ns: u64,
    pub dt_ns: u64,
    pub len: u32,
    /// Who the producer is ([`queue_source`]): the executor follows one producer at a time, and an
    /// operator's queue takes over from autonomy at once (`fkd_common::producer`). Not recorded: the
    /// actuation record says which source was followed.
    pub source: u32,
    pub controls: [Control; MAX_STEPS],
}

/// Who publishes a control queue ([`ControlQueue::source`]); a higher value takes over from a lower one at
/// once, an equal or lower one only after the followed producer fell silent (`fkd_common::producer`).
pub mod queue_source {
    /// Not said (an older or foreign producer): ranked with autonomy.
    pub const UNSPECIFIED: u32 = 0;
    /// The updater: plans of the optimizer.
    pub const AUTONOMY: u32 = 1;
    /// A human at the controls (fkd-teleop, fkd-const-control): takes over from autonomy at once.
    pub const OPERATOR: u32 = 2;

    /// The rank a source competes with: unknown values count as [`UNSPECIFIED`].
    pub fn rank(source: u32) -> u32 {
        match source {
            OPERATOR => 2,
            _ => 1,
        }
    }

    /// A short name for logs and the monitor.
    pub fn name(source: u32) -> &'static str {
        match source {
            AUTONOMY => "autonomy",
            OPERATOR => "operator",
            UNSPECIFIED => "unspecified",
            _ => "unknown",
        }
    }
}

impl Default for ControlQueue {
    fn default() -> Self {
        Self {
            seq: 0,
            t_pub_ns: 0,
            src_seq: 0,
            src_t_ns: 0,
            t_start_ns: 0,
            dt_ns: 0,
            len: 0,
            source: queue_source::UNSPECIFIED,
            controls: [Control::default(); MAX_STEPS],
        }
    }
}

impl ControlQueue {
    /// The control of the slot that contains `now_ns`, with the slot's start time, or `None` when the
    /// queue does not cover `now_ns` (empty, not started yet, or run out).
    pub fn slot_at(&self, now_ns: u64) -> Option<(u64, Control)> {
        if self.dt_ns == 0 || now_ns < self.t_start_ns {
            return None;
        }
        let len = (self.len as usize).min(MAX_STEPS);
        let i = ((now_ns - self.t_start_ns) / self.dt_ns) as usize;
        if i < len {
            Some((self.t_start_ns + i as u64 * self.dt_ns, self.controls[i]))
        } else {
            None
        }
    }

    /// The end of the last slot.
    pub fn t_end_ns(&self) -> u64 {
        self.t_start_ns + (self.len as u64).min(MAX_STEPS as u64) * self.dt_ns
    }
}

/// What the executor did in one period.
pub mod actuation_mode {
    /// Drove with the control of the current slot.
    pub const DRIVE: u8 = 0;
    /// No control for the current slot, but the last one is younger than `max_staleness`: held it.
    pub const HOLD: u8 = 1;
    /// Watchdog: no valid control for longer than `max_staleness`, or shutting down: braking, servo centred.
    pub const BRAKE: u8 = 2;
}

/// The executor's record of what it actually sent to the VESC in one period, after limits: the training
/// label of the learning pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::Actuation")]
#[repr(C)]
pub struct Actuation {
    pub seq: u64,
    /// When writing the frames completed.
    pub t_ns: u64,
    /// The deadline of this period.
    pub t_deadline_ns: u64,
    /// When the loop woke up for it (`t_wake_ns - t_deadline_ns` is the period's jitter).
    pub t_wake_ns: u64,
    /// Provenance: the control queue the control came from (its `seq` and publish time; 0 when braking).
    pub src_seq: u64,
    pub src_t_ns: u64,
    /// Start of the queue slot the control came from (0 when braking).
    pub slot_t_ns: u64,
    /// The control after clipping and rate limits (zero when braking).
    pub control: Control,
    /// Steering angle [rad] after limits.
    pub steer: f64,
    pub erpm: f64,
    pub servo: f64,
    /// Brake current [A], non-zero only when braking.
    pub brake_current: f64,
    pub mode: u8,
    /// 1 when the serial port was written successfully this period.
    pub serial_ok: u8,
    /// The [`queue_source`] of the producer the executor follows (`UNSPECIFIED` before the first queue).
    pub source: u8,
    /// How many times the executor changed the producer it follows (wrapping): a change between two
    /// actuations is a hand-over, which the executor also logs with the new producer's node.
    pub handovers: u8,
    pub _pad: [u8; 4],
}

/// The simulator's ground truth (for evaluation only, never for control).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Encode, Decode)]
#[type_name("fkd::GroundTruth")]
#[repr(C)]
pub struct GroundTruth {
    pub seq: u64,
    pub t_ns: u64,
    pub state: State,
    /// Actual steering angle [rad].
    pub steer: f64,
    /// Actual motor ERPM.
    pub erpm: f64,
    /// Longitudinal and lateral acceleration of the centre of mass in the body frame [m/s^2] (the friction
    /// limit bounds it: |a| <= mu g).
    pub ax: f64,
    pub ay: f64,
    /// 1 when the ESC is driving, 0 when it released the motor (command timeout), 2 when braking.
    pub esc_mode: u32,
    pub _pad: u32,
}

// Recording encodings of the two large messages: only the `len` used slots are written (the rest of the
// fixed arrays is zero), so a recording holds what was sent, not 100 slots of padding.

fn used(len: u32) -> usize {
    (len as usize).min(MAX_STEPS)
}

fn too_long(len: u32) -> bincode::error::DecodeError {
    bincode::error::DecodeError::OtherString(format!("len {len} is more than the {MAX_STEPS} steps a message holds"))
}

impl Encode for ControlPlan {
    fn encode<E: bincode::enc::Encoder>(&self, e: &mut E) -> Result<(), bincode::error::EncodeError> {
        (self.seq, self.t_pub_ns, self.src_seq, self.src_t_ns, self.t_origin_ns, self.dt_ns).encode(e)?;
        let n = used(self.len);
        (n as u32, self.status, self.iterations, self.cost, self.solve_ns).encode(e)?;
        for i in 0..n {
            self.controls[i].encode(e)?;
            self.predicted[i].encode(e)?;
        }
        Ok(())
    }
}

impl<Ctx> Decode<Ctx> for ControlPlan {
    fn decode<D: bincode::de::Decoder<Context = Ctx>>(d: &mut D) -> Result<Self, bincode::error::DecodeError> {
        let mut p = ControlPlan::default();
        (p.seq, p.t_pub_ns, p.src_seq, p.src_t_ns, p.t_origin_ns, p.dt_ns) = Decode::decode(d)?;
        (p.len, p.status, p.iterations, p.cost, p.solve_ns) = Decode::decode(d)?;
        if p.len as usize > MAX_STEPS {
            return Err(too_long(p.len));
        }
        for i in 0..p.len as usize {
            p.controls[i] = Decode::decode(d)?;
            p.predicted[i] = Decode::decode(d)?;
        }
        Ok(p)
    }
}
bincode::impl_borrow_decode!(ControlPlan);

impl Encode for ControlQueue {
    fn encode<E: bincode::enc::Encoder>(&self, e: &mut E) -> Result<(), bincode::error::EncodeError> {
        (self.seq, self.t_pub_ns, self.src_seq, self.src_t_ns, self.t_start_ns, self.dt_ns).encode(e)?;
        let n = used(self.len);
        (n as u32).encode(e)?;
        for c in &self.controls[..n] {
            c.encode(e)?;
        }
        Ok(())
    }
}

impl<Ctx> Decode<Ctx> for ControlQueue {
    fn decode<D: bincode::de::Decoder<Context = Ctx>>(d: &mut D) -> Result<Self, bincode::error::DecodeError> {
        let mut q = ControlQueue::default();
        (q.seq, q.t_pub_ns, q.src_seq, q.src_t_ns, q.t_start_ns, q.dt_ns) = Decode::decode(d)?;
        q.len = Decode::decode(d)?;
        if q.len as usize > MAX_STEPS {
            return Err(too_long(q.len));
        }
        for i in 0..q.len as usize {
            q.controls[i] = Decode::decode(d)?;
        }
        Ok(q)
    }
}
bincode::impl_borrow_decode!(ControlQueue);

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    fn name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: type_name only returns a static string.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn layouts_are_pinned() {
        // A change here is a wire-format change: bump it on purpose and update other-language bindings.
        assert_eq!((size_of::<State>(), align_of::<State>()), (48, 8));
        assert_eq!((size_of::<Control>(), align_of::<Control>()), (16, 8));
        assert_eq!((size_of::<SensorSample>(), align_of::<SensorSample>()), (72, 8));
        assert_eq!((size_of::<VescTelemetry>(), align_of::<VescTelemetry>()), (104, 8));
        assert_eq!((size_of::<StateEstimate>(), align_of::<StateEstimate>()), (96, 8));
        assert_eq!((size_of::<ControlPlan>(), align_of::<ControlPlan>()), (6480, 8));
        assert_eq!((size_of::<ControlQueue>(), align_of::<ControlQueue>()), (1656, 8));
        assert_eq!((size_of::<Actuation>(), align_of::<Actuation>()), (112, 8));
        assert_eq!((size_of::<GroundTruth>(), align_of::<GroundTruth>()), (104, 8));
    }

    #[test]
    fn field_offsets_that_other_languages_rely_on() {
        assert_eq!(core::mem::offset_of!(SensorSample, t_meas_ns), 8);
        assert_eq!(core::mem::offset_of!(SensorSample, state), 24);
        assert_eq!(core::mem::offset_of!(ControlQueue, controls), 56);
        assert_eq!(core::mem::offset_of!(ControlQueue, source), 52);
        assert_eq!(core::mem::offset_of!(Actuation, source), 106);
        assert_eq!(core::mem::offset_of!(Actuation, handovers), 107);
        assert_eq!(core::mem::offset_of!(ControlPlan, controls), 80);
        assert_eq!(core::mem::offset_of!(StateEstimate, flags), 88);
    }

    #[test]
    fn type_names_are_explicit() {
        let names = [
            name::<State>(),
            name::<Control>(),
            name::<SensorSample>(),
            name::<VescTelemetry>(),
            name::<StateEstimate>(),
            name::<ControlPlan>(),
            name::<ControlQueue>(),
            name::<Actuation>(),
            name::<GroundTruth>(),
        ];
        for n in names {
            assert!(n.starts_with("fkd::") && !n.contains("fkd_common"), "{n}");
        }
        let mut unique = names.to_vec();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), names.len());
    }

    #[test]
    fn recordings_hold_only_the_used_slots() {
        let cfg = bincode::config::standard();
        let mut q = ControlQueue { seq: 3, t_start_ns: 7, dt_ns: 50, len: 6, ..Default::default() };
        q.controls[..6].fill(Control { v: 1.5, omega: -0.25 });
        let bytes = bincode::encode_to_vec(q, cfg).unwrap();
        assert!(bytes.len() < 6 * 16 + 40, "{} bytes", bytes.len());
        let (back, _): (ControlQueue, usize) = bincode::decode_from_slice(&bytes, cfg).unwrap();
        assert_eq!(back, q);
        let mut p = ControlPlan { seq: 1, len: 20, cost: 0.5, iterations: 4, ..Default::default() };
        p.controls[19] = Control { v: 2.0, omega: 0.1 };
        p.predicted[19] = State { x: 1.0, ..Default::default() };
        let bytes = bincode::encode_to_vec(p, cfg).unwrap();
        let (back, _): (ControlPlan, usize) = bincode::decode_from_slice(&bytes, cfg).unwrap();
        assert_eq!(back, p);
        // A corrupt length is an error, never a read past the arrays.
        let mut bad = ControlQueue { len: 1000, ..Default::default() };
        let bytes = bincode::encode_to_vec(bad, cfg).unwrap();
        let (back, _): (ControlQueue, usize) = bincode::decode_from_slice(&bytes, cfg).unwrap();
        assert_eq!(back.len as usize, MAX_STEPS, "encoding clamps the length");
        bad.len = 3;
        let mut bytes = bincode::encode_to_vec(bad, cfg).unwrap();
        let at = bytes.len() - 3 * 16 - 1; // the len byte (varint 3)
        bytes[at] = 200; // len 200 > MAX_STEPS
        assert!(bincode::decode_from_slice::<ControlQueue, _>(&bytes, cfg).is_err());
    }

    #[test]
    fn queue_slot_lookup() {
        let mut q = ControlQueue { t_start_ns: 1_000, dt_ns: 100, len: 3, ..Default::default() };
        for i in 0..3 {
            q.controls[i] = Control { v: i as f64, omega: 0.0 };
        }
        assert_eq!(q.slot_at(999), None);
        assert_eq!(q.slot_at(1_000), Some((1_000, q.controls[0])));
        assert_eq!(q.slot_at(1_199), Some((1_100, q.controls[1])));
        assert_eq!(q.slot_at(1_299), Some((1_200, q.controls[2])));
        assert_eq!(q.slot_at(1_300), None);
        assert_eq!(q.t_end_ns(), 1_300);
        q.len = 1000; // a corrupt length never reads past the array
        assert!(q.slot_at(1_000 + 100 * MAX_STEPS as u64).is_none());
        q.dt_ns = 0;
        assert_eq!(q.slot_at(1_000), None);
    }
}
