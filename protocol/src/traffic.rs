//! Traffic classes: the one place that maps what a message is to Zenoh QoS, so every publisher of
//! a class behaves the same and the mapping can be tuned once.
//!
//! Zenoh serves priorities strictly (a lower number goes first) per link, so control traffic
//! overtakes a 64 MiB sample batch that is mid-flight instead of waiting behind it.

use zenoh::qos::{CongestionControl, Priority};

/// What kind of traffic a publisher, put or reply carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrafficClass {
    /// Small messages that must arrive and should arrive fast: leases, revokes, credits, lease
    /// outcomes, desired state, fleet status, acks, eval jobs. Blocking under congestion is
    /// right: they are tiny, and losing a credit or a lease would stall the pipeline. Fleet status
    /// is here, not in [`TrafficClass::Telemetry`], because the rollout controller acts on its
    /// changes (a robot reporting a rejected checkpoint triggers a rollback).
    Control,
    /// Periodic messages where the next one supersedes the last: worker heartbeats, episode
    /// offers (re-sent until acknowledged). Dropped under congestion rather than delaying
    /// anything.
    Telemetry,
    /// Large payloads: sample batches, checkpoint and episode chunks. Lowest data priority so it
    /// never delays control; blocking, because the credit protocol already bounds what is in
    /// flight and a dropped batch would have to be re-leased.
    Bulk,
}

/// The Zenoh QoS of a class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrafficSettings {
    /// Zenoh priority.
    pub priority: Priority,
    /// Behaviour when the outgoing queue is full.
    pub congestion_control: CongestionControl,
    /// Send immediately without batching with other messages (lower latency, lower throughput).
    pub express: bool,
}

impl TrafficClass {
    /// The settings for this class.
    pub fn settings(self) -> TrafficSettings {
        match self {
            TrafficClass::Control => TrafficSettings {
                priority: Priority::InteractiveHigh,
                congestion_control: CongestionControl::Block,
                express: true,
            },
            TrafficClass::Telemetry => TrafficSettings {
                priority: Priority::Data,
                congestion_control: CongestionControl::Drop,
                express: false,
            },
            TrafficClass::Bulk => TrafficSettings {
                priority: Priority::DataLow,
                congestion_control: CongestionControl::Block,
                express: false,
            },
        }
    }

    /// Applies the class to any Zenoh builder with QoS (publisher, put, reply, get, and
    /// zenoh-ext's advanced publisher): `traffic.apply(session.declare_publisher(key))`.
    pub fn apply<B: zenoh::internal::traits::QoSBuilderTrait>(self, builder: B) -> B {
        let s = self.settings();
        builder.priority(s.priority).congestion_control(s.congestion_control).express(s.express)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_overtakes_bulk() {
        let (c, t, b) =
            (TrafficClass::Control.settings(), TrafficClass::Telemetry.settings(), TrafficClass::Bulk.settings());
        // Lower Priority value = served first.
        assert!((c.priority as u8) < (t.priority as u8));
        assert!((t.priority as u8) < (b.priority as u8));
        assert_eq!(c.congestion_control, CongestionControl::Block);
        assert_eq!(t.congestion_control, CongestionControl::Drop);
        assert_eq!(b.congestion_control, CongestionControl::Block);
        assert!(!matches!(b.priority, Priority::RealTime | Priority::InteractiveHigh));
    }
}
