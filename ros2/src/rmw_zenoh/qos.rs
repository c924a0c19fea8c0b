//! QoS as a liveliness token carries it. rmw_zenoh matches publishers and subscriptions
//! whatever their QoS (Zenoh delivers either way); the token tells `ros2 topic info -v` and
//! other nodes what each endpoint asked for.

use crate::error::{Error, Result};

/// `rmw_qos_reliability_policy_e`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    /// Retransmit until delivered (rmw_zenoh's default).
    Reliable = 1,
    /// May drop: what camera drivers publish with (the sensor-data profile).
    BestEffort = 2,
}

/// `rmw_qos_durability_policy_e`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// Late joiners get the last samples.
    TransientLocal = 1,
    /// Only live samples (rmw_zenoh's default).
    Volatile = 2,
}

/// `rmw_qos_history_policy_e`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum History {
    /// Keep the last `depth` samples (rmw_zenoh's default).
    KeepLast = 1,
    /// Keep everything.
    KeepAll = 2,
}

/// The QoS parts navifleet sets; deadline, lifespan and liveliness stay at rmw_zenoh's
/// defaults (infinite, automatic).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Reliability.
    pub reliability: Reliability,
    /// Durability.
    pub durability: Durability,
    /// History.
    pub history: History,
    /// History depth.
    pub depth: u32,
}

impl Qos {
    /// rmw_zenoh's default profile (`qos.cpp`): reliable, volatile, keep last 42.
    pub const RMW_ZENOH_DEFAULT: Qos = Qos {
        reliability: Reliability::Reliable,
        durability: Durability::Volatile,
        history: History::KeepLast,
        depth: 42,
    };
    /// `rmw_qos_profile_default` as rclcpp nodes use it: keep last 10, reliable, volatile.
    pub const DEFAULT: Qos = Qos { depth: 10, ..Qos::RMW_ZENOH_DEFAULT };
    /// `rmw_qos_profile_sensor_data`: best effort, keep last 5 (camera topics).
    pub const SENSOR_DATA: Qos = Qos { reliability: Reliability::BestEffort, depth: 5, ..Qos::RMW_ZENOH_DEFAULT };

    /// The token's QoS part.
    pub fn to_keyexpr(&self) -> String {
        let d = Qos::RMW_ZENOH_DEFAULT;
        let part = |v: u32, default: u32| if v == default { String::new() } else { v.to_string() };
        format!(
            "{}:{}:{},{}:,:,:,,",
            part(self.reliability as u32, d.reliability as u32),
            part(self.durability as u32, d.durability as u32),
            part(self.history as u32, d.history as u32),
            part(self.depth, d.depth),
        )
    }

    /// Parses a token's QoS part (deadline, lifespan and liveliness must be numbers or empty;
    /// their values are not kept).
    pub fn parse(s: &str) -> Result<Qos> {
        let bad = |reason: String| Error::wire("QoS", format!("{s:?}: {reason}"));
        let parts: Vec<&str> = s.split(':').collect();
        if parts.len() != 6 {
            return Err(bad(format!("{} `:`-separated parts, expected 6", parts.len())));
        }
        let number = |v: &str| -> Result<Option<u64>> {
            if v.is_empty() { Ok(None) } else { v.parse().map(Some).map_err(|_| bad(format!("{v:?} is not a number"))) }
        };
        let sub = |p: &str, n: usize| -> Result<Vec<Option<u64>>> {
            let v: Vec<&str> = p.split(',').collect();
            if v.len() != n {
                return Err(bad(format!("{p:?} has {} `,`-separated values, expected {n}", v.len())));
            }
            v.into_iter().map(number).collect()
        };
        let d = Qos::RMW_ZENOH_DEFAULT;
        let reliability = match number(parts[0])? {
            None | Some(0) => d.reliability,
            Some(1) => Reliability::Reliable,
            Some(2) => Reliability::BestEffort,
            Some(v) => return Err(bad(format!("reliability {v}"))),
        };
        let durability = match number(parts[1])? {
            None | Some(0) => d.durability,
            Some(1) => Durability::TransientLocal,
            Some(2) => Durability::Volatile,
            Some(v) => return Err(bad(format!("durability {v}"))),
        };
        let history_parts = sub(parts[2], 2)?;
        let history = match history_parts[0] {
            None | Some(0) => d.history,
            Some(1) => History::KeepLast,
            Some(2) => History::KeepAll,
            Some(v) => return Err(bad(format!("history {v}"))),
        };
        let depth = match history_parts[1] {
            None => d.depth,
            Some(v) => u32::try_from(v).map_err(|_| bad(format!("depth {v}")))?,
        };
        sub(parts[3], 2)?;
        sub(parts[4], 2)?;
        sub(parts[5], 3)?;
        Ok(Qos { reliability, durability, history, depth })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_left_empty_and_parse_back() {
        assert_eq!(Qos::RMW_ZENOH_DEFAULT.to_keyexpr(), "::,:,:,:,,");
        assert_eq!(Qos::DEFAULT.to_keyexpr(), "::,10:,:,:,,");
        assert_eq!(Qos::SENSOR_DATA.to_keyexpr(), "2::,5:,:,:,,");
        for q in [Qos::RMW_ZENOH_DEFAULT, Qos::DEFAULT, Qos::SENSOR_DATA] {
            assert_eq!(Qos::parse(&q.to_keyexpr()).unwrap(), q);
        }
        // Another node's explicit deadline parses.
        assert_eq!(Qos::parse("1:2:1,7:1,500:,:1,,").unwrap().depth, 7);
    }

    #[test]
    fn malformed_qos_is_an_error() {
        for s in ["", "::,:,:,", "::,:,:,:,,:", "3::,:,:,:,,", ":::,:,:,,", "::,x:,:,:,,", "::,99999999999:,:,:,,"] {
            assert!(Qos::parse(s).is_err(), "{s:?}");
        }
    }
}
