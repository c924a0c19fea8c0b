//! Health gates: the text form operators write (`success>=0.8,collisions<=0.5`), parsed into the
//! wire [`Gate`], and judging a gate against the fleet's health or an evaluation summary.
//!
//! Syntax: comma-separated conditions `metric op value`, whitespace allowed around each part;
//! metrics `success` (fraction of episodes reaching the goal), `collisions` and `interventions`
//! (per episode), `latency_p99_ms` (the worst robot's p99 inference latency); operators `>=`,
//! `<=`, `>`, `<`. An empty text is a gate without conditions.

use navifleet_protocol::{EvalSummary, Gate, GateCondition, GateMetric, GateOp, MAX_GATE_CONDITIONS};

/// Why a gate expression does not parse. Each variant quotes the offending condition.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GateError {
    /// Two commas in a row, or a trailing comma.
    #[error("gate {gate:?}: condition {index} is empty")]
    Empty {
        /// The whole expression.
        gate: String,
        /// 1-based position of the empty condition.
        index: usize,
    },
    /// A condition without `>=`, `<=`, `>` or `<`.
    #[error("gate condition {condition:?} has no comparison (>=, <=, > or <)")]
    NoOperator {
        /// The condition.
        condition: String,
    },
    /// A metric name that is not one of the four.
    #[error(
        "gate condition {condition:?}: unknown metric {metric:?} (success, collisions, interventions, latency_p99_ms)"
    )]
    UnknownMetric {
        /// The condition.
        condition: String,
        /// The name given.
        metric: String,
    },
    /// The value is not a finite number.
    #[error("gate condition {condition:?}: {value:?} is not a finite number")]
    BadValue {
        /// The condition.
        condition: String,
        /// The value given.
        value: String,
    },
    /// A value no measurement can have (a negative count, a success rate above 1).
    #[error("gate condition {condition:?}: {reason}")]
    OutOfRange {
        /// The condition.
        condition: String,
        /// The allowed range.
        reason: &'static str,
    },
    /// More conditions than the wire allows.
    #[error("gate has {count} conditions, at most {MAX_GATE_CONDITIONS} allowed")]
    TooMany {
        /// Conditions given.
        count: usize,
    },
}

/// Parses a gate expression (see the module docs).
pub fn parse_gate(text: &str) -> Result<Gate, GateError> {
    if text.trim().is_empty() {
        return Ok(Gate::default());
    }
    let parts: Vec<&str> = text.split(',').collect();
    if parts.len() > MAX_GATE_CONDITIONS {
        return Err(GateError::TooMany { count: parts.len() });
    }
    let conditions = parts
        .iter()
        .enumerate()
        .map(|(i, part)| {
            let part = part.trim();
            if part.is_empty() {
                return Err(GateError::Empty { gate: text.to_owned(), index: i + 1 });
            }
            parse_condition(part)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Gate { conditions })
}

fn parse_condition(text: &str) -> Result<GateCondition, GateError> {
    // Two-character operators first, so `>=` is not read as `>` followed by `=0.8`.
    let ops = [(">=", GateOp::AtLeast), ("<=", GateOp::AtMost), (">", GateOp::Above), ("<", GateOp::Below)];
    let (at, symbol, op) = ops
        .iter()
        .filter_map(|&(symbol, op)| text.find(symbol).map(|at| (at, symbol, op)))
        .min_by_key(|&(at, symbol, _)| (at, std::cmp::Reverse(symbol.len())))
        .ok_or_else(|| GateError::NoOperator { condition: text.to_owned() })?;
    let name = text[..at].trim();
    let value = text[at + symbol.len()..].trim();
    let metric = GateMetric::from_name(name)
        .ok_or_else(|| GateError::UnknownMetric { condition: text.to_owned(), metric: name.to_owned() })?;
    let threshold = value
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| GateError::BadValue { condition: text.to_owned(), value: value.to_owned() })?;
    let out_of_range = |reason| Err(GateError::OutOfRange { condition: text.to_owned(), reason });
    match metric {
        GateMetric::Success if !(0.0..=1.0).contains(&threshold) => out_of_range("success is a fraction in 0..=1"),
        _ if threshold < 0.0 => out_of_range("counts and latencies are never negative"),
        _ => Ok(GateCondition { metric, op, threshold }),
    }
}

/// What a gate says about a set of values.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every condition holds.
    Pass,
    /// At least one condition fails: one description per failing condition.
    Fail(Vec<String>),
    /// Nothing fails, but some condition has no value yet.
    Unknown,
}

/// Judges every condition of `gate` whose metric `value` knows (`None` = unknown). Conditions in
/// `skip` are left out (an evaluation measures no latency or interventions).
pub fn judge(gate: &Gate, value: impl Fn(GateMetric) -> Option<f64>, skip: &[GateMetric]) -> Verdict {
    let mut failed = Vec::new();
    let mut unknown = false;
    for c in gate.conditions.iter().filter(|c| !skip.contains(&c.metric)) {
        match value(c.metric) {
            Some(v) if c.holds(v) => {}
            Some(v) => {
                failed.push(format!("{} {} (needs {}{})", c.metric.name(), fmt_value(v), c.op.symbol(), c.threshold))
            }
            None => unknown = true,
        }
    }
    match (failed.is_empty(), unknown) {
        (false, _) => Verdict::Fail(failed),
        (true, true) => Verdict::Unknown,
        (true, false) => Verdict::Pass,
    }
}

/// Metrics an evaluation on the simulator does not measure (robots report them, workers do not).
pub const NOT_IN_EVAL: [GateMetric; 2] = [GateMetric::Interventions, GateMetric::LatencyP99Ms];

/// An evaluation summary's value for `metric` (success rate and collisions per episode).
pub fn eval_value(summary: &EvalSummary, metric: GateMetric) -> Option<f64> {
    match metric {
        GateMetric::Success => Some(f64::from(summary.success_rate)),
        GateMetric::Collisions => Some(f64::from(summary.collisions_per_episode)),
        GateMetric::Interventions | GateMetric::LatencyP99Ms => None,
    }
}

/// A value as it appears in events and tables: at most three decimals, no trailing zeros.
pub fn fmt_value(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_owned() }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn parses_every_metric_and_operator() {
        let g = parse_gate(" success>=0.8, collisions <= 0.5,interventions<0.1 ,latency_p99_ms>2").unwrap();
        let got: Vec<(GateMetric, GateOp, f64)> = g.conditions.iter().map(|c| (c.metric, c.op, c.threshold)).collect();
        assert_eq!(
            got,
            [
                (GateMetric::Success, GateOp::AtLeast, 0.8),
                (GateMetric::Collisions, GateOp::AtMost, 0.5),
                (GateMetric::Interventions, GateOp::Below, 0.1),
                (GateMetric::LatencyP99Ms, GateOp::Above, 2.0),
            ]
        );
        assert_eq!(parse_gate(&g.to_string()).unwrap(), g, "display round-trips");
        assert_eq!(parse_gate("  ").unwrap(), Gate::default());
    }

    #[test]
    fn malformed_gates_are_typed_errors() {
        assert!(matches!(parse_gate("success>=0.8,,collisions<1"), Err(GateError::Empty { index: 2, .. })));
        assert!(matches!(parse_gate("success>=0.8,"), Err(GateError::Empty { index: 2, .. })));
        assert!(matches!(parse_gate("success=0.8"), Err(GateError::NoOperator { .. })));
        assert!(matches!(parse_gate("speed>=1"), Err(GateError::UnknownMetric { metric, .. }) if metric == "speed"));
        assert!(matches!(parse_gate("success>=high"), Err(GateError::BadValue { .. })));
        assert!(matches!(parse_gate("success>=inf"), Err(GateError::BadValue { .. })));
        assert!(matches!(parse_gate("success>="), Err(GateError::BadValue { .. })));
        assert!(matches!(parse_gate("success>=1.5"), Err(GateError::OutOfRange { .. })));
        assert!(matches!(parse_gate("collisions<=-1"), Err(GateError::OutOfRange { .. })));
        assert!(matches!(parse_gate("success>=><0.5"), Err(GateError::BadValue { .. })));
        let many = ["success>=0.1"; MAX_GATE_CONDITIONS + 1].join(",");
        assert!(matches!(parse_gate(&many), Err(GateError::TooMany { .. })));
    }

    #[test]
    fn judging_names_the_failing_conditions() {
        let g = parse_gate("success>=0.8,collisions<=0.5,latency_p99_ms<50").unwrap();
        let all = |s: f64, c: f64, l: Option<f64>| {
            move |m: GateMetric| match m {
                GateMetric::Success => Some(s),
                GateMetric::Collisions => Some(c),
                GateMetric::LatencyP99Ms => l,
                GateMetric::Interventions => None,
            }
        };
        assert_eq!(judge(&g, all(0.9, 0.1, Some(10.0)), &[]), Verdict::Pass);
        assert_eq!(judge(&g, all(0.9, 0.1, None), &[]), Verdict::Unknown);
        assert_eq!(judge(&g, all(0.9, 0.1, None), &NOT_IN_EVAL), Verdict::Pass);
        match judge(&g, all(0.5, 0.1, None), &[]) {
            Verdict::Fail(why) => assert_eq!(why, ["success 0.5 (needs >=0.8)"]),
            other => panic!("{other:?}"),
        }
        let summary = EvalSummary {
            episodes: 10,
            success_rate: 0.7,
            collisions_per_episode: 0.0,
            mean_path_length_m: 1.0,
            mean_time_s: 1.0,
        };
        assert!(matches!(judge(&g, |m| eval_value(&summary, m), &NOT_IN_EVAL), Verdict::Fail(_)));
    }
}
