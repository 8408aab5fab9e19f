//! One producer at a time: which of several publishers on one topic a consumer follows.
//!
//! iceoryx2 lets any process of the user publish on a service, so a second program (a stale test script,
//! a teleop left running, a bug) could send control queues or plans beside the system's own. A consumer
//! that took the newest sample of any publisher would be steered by both in turn. Instead, the executor (on
//! `queue`) and the updater (on `plan`) pass every sample's publisher through a [`ProducerGate`]:
//!
//! - the first publisher heard is followed;
//! - a sample of another publisher is **ignored** (counted, and logged by the consumer) while the followed
//!   one is alive, i.e. was heard within `handover` of now (by the consumer's clock on arrival, not by the
//!   sample's own time stamps, which the producer writes);
//! - it **takes over** when the followed one has been silent for longer than `handover` (it died, hangs,
//!   or was restarted and now publishes through a new publisher), or at once when it ranks higher
//!   (a queue's [`queue_source`](crate::queue_source): an operator's teleop takes over from autonomy; when
//!   the operator's program exits, autonomy takes back over after `handover`).
//!
//! The identity is iceoryx2's publisher id from the sample header, which a payload cannot forge. Pure:
//! time comes in as an argument.

/// A publisher's identity (iceoryx2's `UniquePublisherId`).
pub type ProducerId = u128;

/// What the gate decided for one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// From the followed producer.
    Follow,
    /// From a producer that now becomes the followed one; `previous` is the one it replaces (`None` for
    /// the first), `preempted` whether it took over by rank while the previous one was still alive.
    TakeOver { previous: Option<ProducerId>, preempted: bool },
    /// From another producer while the followed one is alive: not to be used.
    Ignore { followed: ProducerId },
}

impl Admission {
    /// Whether the sample is to be used.
    pub fn accepted(&self) -> bool {
        !matches!(self, Admission::Ignore { .. })
    }
}

#[derive(Debug, Clone, Copy)]
struct Followed {
    id: ProducerId,
    rank: u32,
    last_ns: u64,
}

/// The consumer's choice of producer (module docs).
#[derive(Debug, Clone)]
pub struct ProducerGate {
    handover_ns: u64,
    followed: Option<Followed>,
    ignored: u64,
    handovers: u64,
}

impl ProducerGate {
    /// A gate that lets another producer take over after the followed one was silent for `handover_ns`.
    pub fn new(handover_ns: u64) -> Self {
        Self { handover_ns, followed: None, ignored: 0, handovers: 0 }
    }

    /// Decides for a sample of publisher `id` ranked `rank` (higher takes over at once) that arrived at
    /// `now_ns`.
    pub fn admit(&mut self, id: ProducerId, rank: u32, now_ns: u64) -> Admission {
        let decision = match self.followed {
            None => Admission::TakeOver { previous: None, preempted: false },
            Some(f) if f.id == id => Admission::Follow,
            Some(f) if rank > f.rank => Admission::TakeOver { previous: Some(f.id), preempted: true },
            Some(f) if now_ns.saturating_sub(f.last_ns) > self.handover_ns => {
                Admission::TakeOver { previous: Some(f.id), preempted: false }
            }
            Some(f) => Admission::Ignore { followed: f.id },
        };
        match decision {
            Admission::Follow => {
                let f = self.followed.as_mut().expect("followed");
                f.last_ns = f.last_ns.max(now_ns);
                f.rank = rank;
            }
            Admission::TakeOver { .. } => {
                if self.followed.is_some() {
                    self.handovers += 1;
                }
                self.followed = Some(Followed { id, rank, last_ns: now_ns });
            }
            Admission::Ignore { .. } => self.ignored += 1,
        }
        decision
    }

    /// The followed producer, if any.
    pub fn followed(&self) -> Option<ProducerId> {
        self.followed.map(|f| f.id)
    }

    /// Samples ignored so far.
    pub fn ignored(&self) -> u64 {
        self.ignored
    }

    /// Times another producer took over from a followed one.
    pub fn handovers(&self) -> u64 {
        self.handovers
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_first_producer_is_followed_and_a_second_ignored_while_it_lives() {
        let mut g = ProducerGate::new(300 * MS);
        assert_eq!(g.admit(1, 1, 0), Admission::TakeOver { previous: None, preempted: false });
        for k in 1..20 {
            assert_eq!(g.admit(1, 1, k * 50 * MS), Admission::Follow);
            assert_eq!(g.admit(2, 1, k * 50 * MS + MS), Admission::Ignore { followed: 1 });
        }
        assert_eq!((g.followed(), g.ignored(), g.handovers()), (Some(1), 19, 0));
    }

    #[test]
    fn a_silent_producer_is_replaced_after_the_handover_time_not_before() {
        let mut g = ProducerGate::new(300 * MS);
        g.admit(1, 1, 0);
        g.admit(1, 1, 100 * MS);
        // 300 ms of silence is still alive, 301 ms is not.
        assert_eq!(g.admit(2, 1, 400 * MS), Admission::Ignore { followed: 1 });
        assert_eq!(g.admit(2, 1, 401 * MS), Admission::TakeOver { previous: Some(1), preempted: false });
        // The old one is now the other one.
        assert_eq!(g.admit(1, 1, 402 * MS), Admission::Ignore { followed: 2 });
        assert_eq!((g.followed(), g.handovers()), (Some(2), 1));
    }

    #[test]
    fn an_operator_takes_over_at_once_and_autonomy_only_after_it_falls_silent() {
        let (autonomy, operator) = (1, 2);
        let mut g = ProducerGate::new(300 * MS);
        g.admit(10, autonomy, 0);
        assert_eq!(g.admit(20, operator, 10 * MS), Admission::TakeOver { previous: Some(10), preempted: true });
        assert_eq!(g.admit(10, autonomy, 20 * MS), Admission::Ignore { followed: 20 });
        assert_eq!(g.admit(20, operator, 50 * MS), Admission::Follow);
        // A second operator waits like anyone of equal rank.
        assert_eq!(g.admit(30, operator, 60 * MS), Admission::Ignore { followed: 20 });
        assert_eq!(g.admit(10, autonomy, 351 * MS), Admission::TakeOver { previous: Some(20), preempted: false });
    }

    #[test]
    fn time_going_backwards_does_not_revive_or_kill_a_producer() {
        let mut g = ProducerGate::new(300 * MS);
        g.admit(1, 1, 1000 * MS);
        g.admit(1, 1, 500 * MS); // an earlier clock reading: last heard stays at 1000 ms
        assert_eq!(g.admit(2, 1, 1200 * MS), Admission::Ignore { followed: 1 });
        assert_eq!(g.admit(2, 1, 1301 * MS).accepted(), true);
    }
}
