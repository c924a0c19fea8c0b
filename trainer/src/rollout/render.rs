//! The admin CLI's output: Markdown tables like `checkpoints` prints, for rollouts (stages,
//! gate values against thresholds, timeline) and the fleet.

use std::fmt::Write;

use navifleet_protocol::{
    AgentState, CheckpointId, EvalStatus, PinView, RobotView, RolloutPhase, RolloutStage, RolloutView, StageState,
};

use super::gate::fmt_value;

/// Characters of a checkpoint id shown in tables.
pub const SHORT_ID: usize = 12;

/// The first [`SHORT_ID`] characters of an id.
pub fn short(id: &CheckpointId) -> &str {
    let s = id.as_str();
    &s[..s.len().min(SHORT_ID)]
}

fn short_opt(id: Option<&CheckpointId>) -> String {
    id.map_or_else(|| "—".to_owned(), |c| short(c).to_owned())
}

/// Unix milliseconds as `YYYY-MM-DD HH:MM:SS` UTC.
pub fn utc(ms: u64) -> String {
    let secs = ms / 1000;
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's civil-from-days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// A duration in ms as `12s`, `4m05s`, `3h02m`.
fn ago(ms: u64) -> String {
    let s = ms / 1000;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

/// A stage as a table cell.
pub fn stage_label(stage: RolloutStage) -> String {
    match stage {
        RolloutStage::Canary => "canary".into(),
        RolloutStage::Wave(n) => format!("wave {n}"),
        RolloutStage::Full => "full".into(),
        RolloutStage::Rollback => "rollback".into(),
    }
}

fn phase_label(p: RolloutPhase) -> &'static str {
    match p {
        RolloutPhase::Running => "running",
        RolloutPhase::Paused => "paused",
        RolloutPhase::Completed => "completed",
        RolloutPhase::RolledBack => "rolled back",
    }
}

fn stage_state_label(s: StageState) -> &'static str {
    match s {
        StageState::Pending => "pending",
        StageState::Active => "active",
        StageState::Promoted => "promoted",
        StageState::RolledBack => "rolled back",
    }
}

fn agent_state_label(s: Option<AgentState>) -> &'static str {
    match s {
        None => "—",
        Some(AgentState::Idle) => "idle",
        Some(AgentState::Fetching) => "fetching",
        Some(AgentState::Verifying) => "verifying",
        Some(AgentState::Running) => "running",
        Some(AgentState::Degraded) => "degraded",
        Some(AgentState::Failed) => "failed",
    }
}

fn robots_cell(robots: &[navifleet_protocol::RobotId]) -> String {
    const SHOWN: usize = 8;
    let mut s: Vec<&str> = robots.iter().take(SHOWN).map(|r| r.as_str()).collect();
    let more = robots.len().saturating_sub(SHOWN);
    let extra = if more > 0 { format!(" +{more}") } else { String::new() };
    if s.is_empty() {
        s.push("—");
    }
    format!("{}{extra}", s.join(", "))
}

/// One rollout: a header, its stages, its gate and its timeline.
pub fn rollout(v: &RolloutView) -> String {
    let mut out = String::new();
    let current = v.current.map(|s| format!(", stage {}", stage_label(s))).unwrap_or_default();
    let _ = writeln!(out, "## rollout {} — group {}: {}{current}\n", v.id, v.group, phase_label(v.phase));
    let _ = writeln!(out, "checkpoint {} (stable before: {})", v.checkpoint, short_opt(v.stable.as_ref()));
    let ended = v.ended_at_ms.map(|t| format!(", ended {}", utc(t))).unwrap_or_default();
    let _ = writeln!(out, "started {}{ended}; {} episodes with the checkpoint\n", utc(v.started_at_ms), v.episodes);
    out.push_str(
        "| stage | share | robots | ready | episodes | state | released |\n|---|---:|---|---:|---:|---|---|\n",
    );
    for s in &v.stages {
        let _ = writeln!(
            out,
            "| {} | {}% | {} | {}/{} | {} | {} | {} |",
            stage_label(s.stage),
            s.percent,
            robots_cell(&s.robots),
            s.ready,
            s.robots.len(),
            s.episodes,
            stage_state_label(s.state),
            s.started_at_ms.map_or_else(|| "—".to_owned(), utc)
        );
    }
    let eval = match &v.eval {
        EvalStatus::Known(s) => format!("{} episodes", s.episodes),
        EvalStatus::Running => "running on the workers".into(),
        EvalStatus::Failed(e) => format!("failed: {e}"),
    };
    let _ = writeln!(out, "\ngate (judged after {} episodes per stage; evaluation: {eval})\n", v.min_episodes);
    out.push_str("| metric | threshold | fleet | evaluation | holds |\n|---|---|---:|---:|---|\n");
    for g in &v.gate_values {
        let c = &g.condition;
        let cell = |x: Option<f64>| x.map_or_else(|| "—".to_owned(), fmt_value);
        let holds = match (g.health.map(|x| c.holds(x)), g.eval.map(|x| c.holds(x))) {
            (Some(false), _) | (_, Some(false)) => "no",
            (Some(true), None | Some(true)) => "yes",
            (None, _) => "not yet",
        };
        let _ = writeln!(
            out,
            "| {} | {}{} | {} | {} | {holds} |",
            c.metric.name(),
            c.op.symbol(),
            fmt_value(c.threshold),
            cell(g.health),
            cell(g.eval)
        );
    }
    if v.gate_values.is_empty() {
        out.push_str("| (no conditions) | | | | |\n");
    }
    out.push_str("\n| time (UTC) | event |\n|---|---|\n");
    for e in &v.timeline {
        let _ = writeln!(out, "| {} | {} |", utc(e.at_ms), e.text.replace('|', "\\|"));
    }
    out
}

/// Several rollouts, or a line saying there are none.
pub fn rollouts(views: &[RolloutView]) -> String {
    if views.is_empty() {
        return "no rollouts".into();
    }
    views.iter().map(rollout).collect::<Vec<_>>().join("\n")
}

/// The fleet table (sorted as given) and the pins.
pub fn fleet(robots: &[RobotView], pins: &[PinView], now_ms: u64) -> String {
    let mut out = String::from(
        "| robot | online | groups | active | standby | desired | state | p50 ms | p99 ms | episodes | successes | collisions | spool | last seen |\n\
         |---|---|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---|\n",
    );
    for r in robots {
        let desired = match (&r.desired, r.desired_stage) {
            (Some(c), Some(stage)) => {
                let pin = if r.pinned { ", pinned" } else { "" };
                format!("{} ({}{pin})", short(c), stage_label(stage))
            }
            _ => "—".into(),
        };
        let seen =
            r.last_seen_ms.map_or_else(|| "never".to_owned(), |t| format!("{} ago", ago(now_ms.saturating_sub(t))));
        let groups = if r.groups.is_empty() { "—".to_owned() } else { r.groups.join(", ") };
        let _ = writeln!(
            out,
            "| {} | {} | {groups} | {} | {} | {desired} | {} | {:.1} | {:.1} | {} | {} | {} | {} ({:.1} MiB) | {seen} |",
            r.robot,
            if r.online { "yes" } else { "no" },
            short_opt(r.active.as_ref()),
            short_opt(r.standby.as_ref()),
            agent_state_label(r.state),
            f64::from(r.latency_p50_us) / 1000.0,
            f64::from(r.latency_p99_us) / 1000.0,
            r.episodes,
            r.successes,
            r.collisions,
            r.spool_episodes,
            r.spool_bytes as f64 / f64::from(1u32 << 20),
        );
    }
    let online = robots.iter().filter(|r| r.online).count();
    let _ = write!(out, "\n{} robots, {online} online", robots.len());
    if !pins.is_empty() {
        out.push_str("\n\n| pinned | checkpoint |\n|---|---|\n");
        for p in pins {
            let _ = writeln!(out, "| {} | {} |", p.target, short(&p.checkpoint));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use navifleet_protocol::{
        EvalSummary, Gate, GateCondition, GateMetric, GateOp, GateValue, RobotId, RolloutId, StageView, TimelineEvent,
    };

    use super::*;

    #[test]
    fn utc_dates() {
        assert_eq!(utc(0), "1970-01-01 00:00:00");
        assert_eq!(utc(951_782_400_000), "2000-02-29 00:00:00");
        assert_eq!(utc(1_797_287_405_123), "2026-12-14 22:30:05");
    }

    #[test]
    fn a_rollout_shows_stages_gate_and_timeline() {
        let c = GateCondition { metric: GateMetric::Success, op: GateOp::AtLeast, threshold: 0.8 };
        let v = RolloutView {
            id: RolloutId::new("r3").unwrap(),
            group: "site-a".into(),
            checkpoint: CheckpointId::from_sha256(&[0xab; 32]),
            stable: None,
            phase: RolloutPhase::Running,
            current: Some(RolloutStage::Wave(1)),
            stages: vec![StageView {
                stage: RolloutStage::Canary,
                percent: 34,
                robots: vec![RobotId::new("r1").unwrap()],
                state: StageState::Promoted,
                ready: 1,
                episodes: 25,
                started_at_ms: Some(1000),
            }],
            gate: Gate { conditions: vec![c] },
            min_episodes: 20,
            gate_values: vec![GateValue { condition: c, health: Some(0.92), eval: Some(0.75) }],
            episodes: 25,
            eval: EvalStatus::Known(EvalSummary {
                episodes: 10,
                success_rate: 0.75,
                collisions_per_episode: 0.0,
                mean_path_length_m: 0.0,
                mean_time_s: 0.0,
            }),
            timeline: vec![TimelineEvent { at_ms: 1000, text: "canary promoted | ok".into() }],
            started_at_ms: 1000,
            ended_at_ms: None,
        };
        let text = rollout(&v);
        assert!(text.contains("group site-a: running, stage wave 1"), "{text}");
        assert!(text.contains("| canary | 34% | r1 | 1/1 | 25 | promoted |"), "{text}");
        assert!(text.contains("| success | >=0.8 | 0.92 | 0.75 | no |"), "{text}");
        assert!(text.contains("canary promoted \\| ok"), "{text}");
    }
}
