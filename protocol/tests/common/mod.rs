//! Shared by the property and fuzz tests: a proptest strategy for every message kind, and one
//! fixed valid example per kind (the fuzzers' seeds).

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

use navifleet_protocol::*;
use proptest::collection::vec;
use proptest::prelude::*;

fn id<T: TryFrom<String> + std::fmt::Debug>() -> impl Strategy<Value = T>
where
    T::Error: std::fmt::Debug,
{
    "[A-Za-z0-9_-]{1,16}".prop_map(|s| T::try_from(s).unwrap())
}

fn ckpt() -> impl Strategy<Value = CheckpointId> {
    any::<[u8; 32]>().prop_map(|h| CheckpointId::from_sha256(&h))
}

fn text() -> impl Strategy<Value = String> {
    ".{0,24}"
}

fn f32s() -> impl Strategy<Value = f32> {
    -1.0e6f32..1.0e6f32
}

fn prior() -> impl Strategy<Value = WirePrior> {
    prop_oneof![Just(WirePrior::Gaussian), Just(WirePrior::Rule), Just(WirePrior::Cvae)]
}

fn oracle() -> impl Strategy<Value = EvalOracle> {
    prop_oneof![Just(EvalOracle::None), Just(EvalOracle::TrueLocalisation), Just(EvalOracle::ExpertActions)]
}

/// Valid statistics: none without ticks, the mean at most the maximum.
fn localization() -> impl Strategy<Value = LocalizationStats> {
    (0u32..500, 0u32..40, 0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0).prop_map(|(ticks, max, share, off, late)| {
        if ticks == 0 {
            LocalizationStats::default()
        } else {
            LocalizationStats {
                ticks,
                mean_abs_nodes: max as f32 * share,
                max_abs_nodes: max,
                off_fraction: off,
                late_off_fraction: late,
            }
        }
    })
}

fn summary() -> impl Strategy<Value = EvalSummary> {
    (any::<u32>(), 0.0f32..=1.0, f32s(), f32s(), f32s()).prop_map(|(episodes, s, c, p, t)| EvalSummary {
        episodes,
        success_rate: s,
        collisions_per_episode: c,
        mean_path_length_m: p,
        mean_time_s: t,
    })
}

fn shard_info() -> impl Strategy<Value = ShardInfo> {
    (id(), any::<u32>(), any::<[u8; 32]>(), text(), any::<u64>()).prop_map(
        |(shard, samples, content_hash, episode, bytes)| ShardInfo { shard, samples, content_hash, episode, bytes },
    )
}

pub fn wire_sample() -> impl Strategy<Value = WireSample> {
    (1u8..=3, 1u16..=6, 1u16..=6, 1u8..=8)
        .prop_flat_map(|(f, h, w, l)| {
            let img = 3 * h as usize * w as usize;
            (
                (Just((f, h, w, l)), id(), any::<u32>()),
                (vec(any::<u8>(), f as usize * img), vec(any::<u8>(), img), vec(f32s(), 2 * l as usize)),
                (any::<u32>(), any::<bool>(), 0.0f32..=1.0, any::<u8>(), [f32s(), f32s()]),
            )
        })
        .prop_map(|(((frames, height, width, waypoints), shard, index), (obs, goal, actions), rest)| WireSample {
            id: SampleRef { shard, index },
            frames,
            height,
            width,
            obs,
            goal,
            waypoints,
            actions,
            distance: rest.0,
            goal_is_negative: rest.1,
            action_mask: rest.2,
            action_category: rest.3,
            goal_pos: rest.4,
        })
}

fn data_messages() -> impl Strategy<Value = AnyMessage> {
    prop_oneof![
        (id(), any::<u64>(), any::<u64>(), any::<[u8; 32]>(), vec(shard_info(), 0..4)).prop_map(
            |(worker, incarnation, seq, sample_config, shards)| {
                AnyMessage::ShardAnnouncement(ShardAnnouncement { worker, incarnation, seq, sample_config, shards })
            }
        ),
        (any::<u64>(), any::<u64>(), id(), proptest::sample::subsequence((0..200u32).collect::<Vec<_>>(), 1..50))
            .prop_flat_map(|(lease, epoch, shard, idx)| (Just((lease, epoch, shard)), Just(idx).prop_shuffle()))
            .prop_flat_map(|(head, indices)| (Just(head), Just(indices), any::<u64>(), any::<u64>(), 1u32..100))
            .prop_map(|((lease, epoch, shard), indices, deadline_ms, seed, max_batch_samples)| {
                AnyMessage::LeaseGrant(LeaseGrant {
                    lease,
                    incarnation: seed.rotate_left(7),
                    epoch,
                    shard,
                    indices,
                    deadline_ms,
                    seed,
                    max_batch_samples,
                })
            }),
        (any::<u64>(), text()).prop_map(|(lease, reason)| AnyMessage::LeaseRevoke(LeaseRevoke { lease, reason })),
        (any::<u64>(), id(), any::<u32>(), vec(wire_sample(), 1..3)).prop_map(|(lease, worker, seq, samples)| {
            AnyMessage::SampleBatch(SampleBatch { lease, worker, seq, samples })
        }),
        (any::<u64>(), any::<u64>(), proptest::option::of(any::<u64>()), any::<u64>()).prop_map(
            |(incarnation, trainer, lease, granted)| AnyMessage::Credit(Credit {
                incarnation,
                trainer,
                lease,
                granted
            })
        ),
        (id(), any::<u64>(), vec((any::<u64>(), any::<u64>()), 0..4), any::<u64>(), any::<u32>(), any::<u64>())
            .prop_map(|(worker, seq, l, samples_sent, queue_depth, uptime_ms)| {
                let leases = l.into_iter().map(|(lease, sent)| LeaseProgress { lease, sent }).collect();
                AnyMessage::WorkerProgress(WorkerProgress { worker, seq, leases, samples_sent, queue_depth, uptime_ms })
            }),
        (any::<u64>(), id(), any::<u32>(), any::<u64>()).prop_map(|(lease, worker, batches, samples)| {
            AnyMessage::LeaseDone(LeaseDone { lease, worker, batches, samples })
        }),
        (any::<u64>(), id(), text(), any::<bool>()).prop_map(|(lease, worker, reason, retryable)| {
            AnyMessage::LeaseFailed(LeaseFailed { lease, worker, reason, retryable })
        }),
    ]
}

fn eval_messages() -> impl Strategy<Value = AnyMessage> {
    let spec = (any::<u32>(), text(), any::<u64>(), text(), any::<u64>())
        .prop_map(|(index, scene, world_seed, task, seed)| EvalEpisodeSpec { index, scene, world_seed, task, seed });
    prop_oneof![
        (
            (any::<u64>(), any::<u64>(), ckpt(), prior(), 0u32..64, 1u32..64),
            (any::<u32>(), text(), vec(spec, 1..4), any::<u64>(), 0u8..=100, oracle()),
        )
            .prop_map(
                |(
                    (eval, job, checkpoint, prior, k, num_samples),
                    (max_steps, sim_config, episodes, deadline_ms, jpeg_quality, oracle),
                )| {
                    AnyMessage::EvalJob(EvalJob {
                        eval,
                        job,
                        checkpoint,
                        prior,
                        k,
                        num_samples,
                        max_steps,
                        sim_config,
                        jpeg_quality,
                        oracle,
                        episodes,
                        deadline_ms,
                    })
                }
            ),
        (
            (any::<u64>(), any::<u64>(), any::<u32>(), id(), ckpt(), text(), any::<u64>(), text()),
            (any::<u64>(), prior(), any::<u32>(), any::<bool>(), text(), any::<u32>(), f32s(), f32s()),
            (f32s(), any::<u32>(), f32s(), vec([f32s(), f32s()], 0..8), proptest::option::of(text())),
            (oracle(), 0usize..3, localization()),
        )
            .prop_map(|((eval, job, episode, worker, checkpoint, scene, world_seed, task), a, b, c)| {
                // The class must agree with success and error (a validation rule): derived from
                // them, with the failure class drawn.
                let outcome = match (&b.4, a.3) {
                    (Some(_), _) => OutcomeClass::Error,
                    (None, true) => OutcomeClass::Success,
                    (None, false) => [OutcomeClass::Lost, OutcomeClass::Collision, OutcomeClass::Timeout][c.1],
                };
                AnyMessage::EvalResult(EvalResult {
                    eval,
                    job,
                    episode,
                    worker,
                    checkpoint,
                    scene,
                    world_seed,
                    task,
                    seed: a.0,
                    prior: a.1,
                    k: a.2,
                    success: a.3,
                    termination: a.4,
                    collisions: a.5,
                    path_length_m: a.6,
                    final_goal_distance_m: a.7,
                    time_s: b.0,
                    steps: b.1,
                    inference_ms: b.2,
                    trace: b.3,
                    error: b.4,
                    oracle: c.0,
                    outcome,
                    localization: c.2,
                })
            }),
    ]
}

fn manifest() -> impl Strategy<Value = CheckpointManifest> {
    (1u32..5000, 0u64..20_000)
        .prop_flat_map(|(chunk_size, total_size)| {
            let n = total_size.div_ceil(u64::from(chunk_size)) as usize;
            (
                (Just((chunk_size, total_size)), vec(any::<[u8; 32]>(), n), ckpt(), proptest::option::of(ckpt())),
                (text(), [f32s(), f32s()], prior(), any::<u64>(), any::<u64>(), vec(any::<u8>(), 0..32)),
                (proptest::option::of(summary()), any::<u64>(), any::<[u8; 32]>(), vec(any::<u8>(), 64)),
            )
        })
        .prop_map(|(((chunk_size, total_size), chunk_sha256, id, parent), a, (eval, created_at_ms, signer, sig))| {
            let stats = WireActionStats { min: [f64::from(a.1[0]), -1.0], max: [f64::from(a.1[1]), 1.0] };
            CheckpointManifest {
                content: ManifestContent {
                    format_version: CHECKPOINT_FORMAT_VERSION,
                    id,
                    parent,
                    model_config_json: a.0,
                    action_stats: stats,
                    prior: a.2,
                    step: a.3,
                    epoch: a.4,
                    loader_cursor: a.5,
                    eval,
                    chunk_size,
                    total_size,
                    chunk_sha256,
                    created_at_ms,
                    signer,
                },
                signature: sig.try_into().unwrap(),
            }
        })
}

fn checkpoint_messages() -> impl Strategy<Value = AnyMessage> {
    prop_oneof![
        manifest().prop_map(AnyMessage::CheckpointManifest),
        (
            ckpt(),
            proptest::option::of(ckpt()),
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
            proptest::option::of(summary())
        )
            .prop_map(|(id, parent, step, epoch, total_size, created_at_ms, eval)| {
                AnyMessage::CheckpointAnnouncement(CheckpointAnnouncement {
                    id,
                    parent,
                    step,
                    epoch,
                    total_size,
                    created_at_ms,
                    eval,
                })
            }),
        (ckpt(), any::<u32>())
            .prop_map(|(checkpoint, index)| AnyMessage::ChunkRequest(ChunkRequest { checkpoint, index })),
        (ckpt(), any::<u32>(), vec(any::<u8>(), 0..512))
            .prop_map(|(checkpoint, index, bytes)| AnyMessage::Chunk(Chunk { checkpoint, index, bytes })),
    ]
}

fn fleet_messages() -> impl Strategy<Value = AnyMessage> {
    let stage = prop_oneof![
        Just(RolloutStage::Canary),
        any::<u32>().prop_map(RolloutStage::Wave),
        Just(RolloutStage::Full),
        Just(RolloutStage::Rollback)
    ];
    let swap = prop_oneof![Just(SwapPolicy::NextTick), Just(SwapPolicy::BetweenEpisodes), Just(SwapPolicy::StageOnly)];
    let state = prop_oneof![
        Just(AgentState::Idle),
        Just(AgentState::Fetching),
        Just(AgentState::Verifying),
        Just(AgentState::Running),
        Just(AgentState::Degraded),
        Just(AgentState::Failed)
    ];
    prop_oneof![
        (id(), any::<u64>(), ckpt(), id(), stage, swap).prop_map(|(robot, seq, checkpoint, rollout, stage, swap)| {
            AnyMessage::FleetDesired(FleetDesired { robot, seq, checkpoint, rollout, stage, swap })
        }),
        (
            (id(), any::<u64>(), proptest::option::of(ckpt()), proptest::option::of(ckpt()), any::<u64>()),
            (proptest::option::of(id()), state, any::<u32>(), any::<u32>()),
            (any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>(), text()),
        )
            .prop_map(|((robot, seq, active, standby, desired_seq), (rollout, state, p50, p99), c)| {
                AnyMessage::FleetStatus(FleetStatus {
                    robot,
                    groups: vec!["canary".into(), "site-a".into()],
                    seq,
                    active,
                    standby: standby.clone(),
                    desired_seq,
                    rollout,
                    state,
                    latency_p50_us: p50,
                    latency_p99_us: p99,
                    overruns: c.0 / 2,
                    episodes: c.0,
                    successes: c.1,
                    collisions: c.2,
                    interventions: c.3,
                    spool_bytes: c.4,
                    spool_episodes: (c.4 % 1000) as u32,
                    rejected: standby,
                    uptime_ms: c.5,
                    message: c.6,
                })
            }),
        (
            id(),
            id(),
            any::<[u8; 32]>(),
            any::<u64>(),
            1u32..1_000_000,
            any::<bool>(),
            any::<u32>(),
            proptest::option::of(ckpt())
        )
            .prop_map(|(robot, episode, sha256, size, chunk_size, success, interventions, checkpoint)| {
                AnyMessage::EpisodeOffer(EpisodeOffer {
                    robot,
                    episode,
                    sha256,
                    size,
                    chunk_size,
                    success,
                    interventions,
                    checkpoint,
                })
            }),
        (id(), id(), any::<u32>(), vec(any::<u8>(), 0..512)).prop_map(|(robot, episode, index, bytes)| {
            AnyMessage::EpisodeChunk(EpisodeChunk { robot, episode, index, bytes })
        }),
        (id(), id(), any::<[u8; 32]>()).prop_map(|(robot, episode, sha256)| AnyMessage::EpisodeAck(EpisodeAck {
            robot,
            episode,
            sha256
        })),
    ]
}

fn group() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_.-]{1,16}"
}

fn gate() -> impl Strategy<Value = Gate> {
    let metric = prop::sample::select(GateMetric::ALL.to_vec());
    let op = prop_oneof![Just(GateOp::AtLeast), Just(GateOp::AtMost), Just(GateOp::Above), Just(GateOp::Below)];
    vec((metric, op, -1.0e3f64..1.0e3), 0..4).prop_map(|c| Gate {
        conditions: c.into_iter().map(|(metric, op, threshold)| GateCondition { metric, op, threshold }).collect(),
    })
}

fn checkpoint_ref() -> impl Strategy<Value = CheckpointRef> {
    prop_oneof![Just(CheckpointRef::Latest), "[0-9a-f]{1,64}".prop_map(CheckpointRef::Prefix)]
}

fn pin_target() -> impl Strategy<Value = PinTarget> {
    prop_oneof![id().prop_map(PinTarget::Robot), group().prop_map(PinTarget::Group), group().prop_map(PinTarget::Name)]
}

fn rollout_stage() -> impl Strategy<Value = RolloutStage> {
    prop_oneof![
        Just(RolloutStage::Canary),
        any::<u32>().prop_map(RolloutStage::Wave),
        Just(RolloutStage::Full),
        Just(RolloutStage::Rollback)
    ]
}

fn agent_state() -> impl Strategy<Value = AgentState> {
    prop_oneof![
        Just(AgentState::Idle),
        Just(AgentState::Fetching),
        Just(AgentState::Verifying),
        Just(AgentState::Running),
        Just(AgentState::Degraded),
        Just(AgentState::Failed)
    ]
}

fn rollout_view() -> impl Strategy<Value = RolloutView> {
    let stage_state = prop_oneof![
        Just(StageState::Pending),
        Just(StageState::Active),
        Just(StageState::Promoted),
        Just(StageState::RolledBack)
    ];
    let stage = (
        rollout_stage(),
        0u8..=100,
        vec(id(), 0..3),
        stage_state,
        any::<u32>(),
        any::<u64>(),
        proptest::option::of(any::<u64>()),
    )
        .prop_map(|(stage, percent, robots, state, ready, episodes, started_at_ms)| StageView {
            stage,
            percent,
            robots,
            state,
            ready,
            episodes,
            started_at_ms,
        });
    let phase = prop_oneof![
        Just(RolloutPhase::Running),
        Just(RolloutPhase::Paused),
        Just(RolloutPhase::Completed),
        Just(RolloutPhase::RolledBack)
    ];
    let eval = prop_oneof![
        summary().prop_map(EvalStatus::Known),
        Just(EvalStatus::Running),
        text().prop_map(EvalStatus::Failed)
    ];
    let event = (any::<u64>(), text()).prop_map(|(at_ms, text)| TimelineEvent { at_ms, text });
    (
        (id(), group(), ckpt(), proptest::option::of(ckpt()), phase, proptest::option::of(rollout_stage())),
        (vec(stage, 0..3), gate(), any::<u64>(), any::<u64>(), eval, vec(event, 0..3)),
        (any::<u64>(), proptest::option::of(any::<u64>()), proptest::option::of(-1.0e3f64..1.0e3)),
    )
        .prop_map(
            |(
                (id, group, checkpoint, stable, phase, current),
                (stages, gate, min_episodes, episodes, eval, timeline),
                (started_at_ms, ended_at_ms, value),
            )| {
                let gate_values = gate
                    .conditions
                    .iter()
                    .map(|&condition| GateValue { condition, health: value, eval: value.map(|v| v / 2.0) })
                    .collect();
                RolloutView {
                    id,
                    group,
                    checkpoint,
                    stable,
                    phase,
                    current,
                    stages,
                    gate,
                    min_episodes,
                    gate_values,
                    episodes,
                    eval,
                    timeline,
                    started_at_ms,
                    ended_at_ms,
                }
            },
        )
}

fn robot_view() -> impl Strategy<Value = RobotView> {
    (
        (id(), any::<bool>(), vec(group(), 0..3), proptest::option::of(ckpt()), proptest::option::of(ckpt())),
        (proptest::option::of(agent_state()), any::<u32>(), any::<u32>(), any::<u64>(), any::<u64>(), any::<u64>()),
        (any::<u32>(), any::<u64>(), proptest::option::of(any::<u64>()), proptest::option::of(rollout_stage())),
        (proptest::option::of(id()), any::<bool>(), text()),
    )
        .prop_map(|((robot, online, groups, active, standby), s, c, (desired_rollout, pinned, message))| {
            RobotView {
                robot,
                online,
                groups,
                desired: active.clone(),
                active,
                standby,
                state: s.0,
                latency_p50_us: s.1,
                latency_p99_us: s.2,
                episodes: s.3,
                successes: s.4,
                collisions: s.5,
                spool_episodes: c.0,
                spool_bytes: c.1,
                last_seen_ms: c.2,
                desired_stage: c.3,
                desired_rollout,
                pinned,
                message,
            }
        })
}

fn rollout_messages() -> impl Strategy<Value = AnyMessage> {
    let waves = proptest::option::of(proptest::sample::subsequence((1u8..=100).collect::<Vec<_>>(), 0..5));
    let spec = (
        checkpoint_ref(),
        group(),
        proptest::option::of(0u32..100),
        waves,
        proptest::option::of(gate()),
        proptest::option::of(any::<u64>()),
    )
        .prop_map(|(checkpoint, group, canary, waves, gate, min_episodes)| RolloutSpec {
            checkpoint,
            group,
            canary,
            waves,
            gate,
            min_episodes,
        });
    let rid = || proptest::option::of(id::<RolloutId>());
    let command = prop_oneof![
        spec.prop_map(RolloutCommand::Start),
        rid().prop_map(|rollout| RolloutCommand::Status { rollout }),
        rid().prop_map(|rollout| RolloutCommand::Pause { rollout }),
        rid().prop_map(|rollout| RolloutCommand::Resume { rollout }),
        rid().prop_map(|rollout| RolloutCommand::Abort { rollout }),
        rid().prop_map(|rollout| RolloutCommand::Rollback { rollout }),
        (pin_target(), checkpoint_ref()).prop_map(|(target, checkpoint)| RolloutCommand::Pin { target, checkpoint }),
        pin_target().prop_map(|target| RolloutCommand::Unpin { target }),
        Just(RolloutCommand::Fleet),
    ];
    let pin = || {
        (prop_oneof![id().prop_map(PinTarget::Robot), group().prop_map(PinTarget::Group)], ckpt())
            .prop_map(|(target, checkpoint)| PinView { target, checkpoint })
    };
    let kind = prop_oneof![
        Just(AdminErrorKind::BadRequest),
        Just(AdminErrorKind::NotFound),
        Just(AdminErrorKind::Conflict),
        Just(AdminErrorKind::Busy),
        Just(AdminErrorKind::Internal)
    ];
    let reply = prop_oneof![
        vec(rollout_view(), 0..2).prop_map(|v| RolloutReply::Ok(RolloutOutcome::Rollouts(v))),
        (vec(robot_view(), 0..3), vec(pin(), 0..2))
            .prop_map(|(robots, pins)| RolloutReply::Ok(RolloutOutcome::Fleet { robots, pins })),
        (pin(), vec(id(), 0..3)).prop_map(|(pin, robots)| RolloutReply::Ok(RolloutOutcome::Pinned { pin, robots })),
        (pin(), vec(id(), 0..3)).prop_map(|(pin, robots)| RolloutReply::Ok(RolloutOutcome::Unpinned { pin, robots })),
        (kind, text()).prop_map(|(kind, message)| RolloutReply::Failed { kind, message }),
    ];
    prop_oneof![
        command.prop_map(|command| AnyMessage::RolloutRequest(RolloutRequest { command })),
        reply.prop_map(AnyMessage::RolloutReply),
    ]
}

fn finite() -> impl Strategy<Value = f64> {
    -1.0e6f64..1.0e6f64
}

/// A valid image: raw RGB8 of its size, or bytes behind a JPEG start-of-image marker.
fn env_image(w: u32, h: u32) -> impl Strategy<Value = EnvImage> {
    prop_oneof![
        vec(any::<u8>(), (w * h * 3) as usize).prop_map(move |data| EnvImage {
            encoding: ImageEncoding::Rgb8,
            width: w,
            height: h,
            data
        }),
        vec(any::<u8>(), 0..32).prop_map(move |tail| {
            let mut data = vec![0xFF, 0xD8, 0xFF];
            data.extend(tail);
            EnvImage { encoding: ImageEncoding::Jpeg, width: w, height: h, data }
        }),
    ]
}

fn env_observation() -> impl Strategy<Value = EnvObservation> {
    (1u32..5, 1u32..5)
        .prop_flat_map(|(w, h)| (env_image(w, h), finite(), finite(), finite(), 0.0f64..1.0e6))
        .prop_map(|(image, x, y, yaw, time_s)| EnvObservation { image, pose: EnvPose { x, y, yaw }, time_s })
}

fn env_info() -> impl Strategy<Value = Vec<EnvInfoEntry>> {
    vec(("[a-z_.]{1,12}", text()).prop_map(|(key, value)| EnvInfoEntry { key, value }), 0..3)
}

fn env_messages() -> impl Strategy<Value = AnyMessage> {
    let task = (text(), any::<u64>(), text(), any::<u64>()).prop_map(|(scene, world_seed, task, seed)| EnvTask {
        scene,
        world_seed,
        task,
        seed,
    });
    let reset = (1u64.., task).prop_map(|(episode, task)| AnyMessage::EnvReset(EnvReset { episode, task }));
    let kind = prop_oneof![Just(EnvActionKind::Velocity), Just(EnvActionKind::Waypoint)];
    let node = |w, h| {
        (env_image(w, h), proptest::option::of([finite(), finite()]))
            .prop_map(|(image, position)| EnvMapNode { image, position })
    };
    let started = (1u32..4, 1u32..4, 1usize..4)
        .prop_flat_map(move |(w, h, n)| {
            (
                (any::<u64>(), text(), text(), kind.clone()),
                (0.1f64..100.0, 0.01f64..10.0, 0.01f64..10.0),
                (vec(node(w, h), n), 0..n as u32, proptest::option::of([finite(), finite()])),
                (env_observation(), env_info()),
            )
        })
        .prop_map(|((episode, map_id, world_id, action), (rate, v, w), (map, goal, goal_position), (obs, info))| {
            AnyMessage::EnvStarted(EnvStarted {
                episode,
                map_id,
                world_id,
                action,
                control_rate_hz: rate,
                max_v: v,
                max_w: w,
                map,
                goal_node: goal,
                goal_position,
                observation: obs,
                info,
            })
        });
    let action = prop_oneof![
        (finite(), finite()).prop_map(|(v, w)| EnvAction::Velocity { v, w }),
        (finite(), finite()).prop_map(|(x, y)| EnvAction::Waypoint { x, y }),
    ];
    let act = (1u64.., 1u32.., action)
        .prop_map(|(episode, step, action)| AnyMessage::EnvAct(EnvAct { episode, step, action }));
    let done = proptest::option::of(prop_oneof![
        Just(EnvTermination::GoalReached),
        Just(EnvTermination::Timeout),
        Just(EnvTermination::Stuck),
        Just(EnvTermination::Cancelled),
        Just(EnvTermination::Failed),
    ]);
    let step = (any::<u64>(), any::<u32>(), env_observation(), any::<bool>(), any::<bool>(), done, env_info())
        .prop_map(|(episode, step, observation, collided, success, done, info)| {
            AnyMessage::EnvStep(EnvStep { episode, step, observation, collided, success, done, info })
        });
    let error_kind = prop_oneof![
        Just(EnvErrorKind::BadRequest),
        Just(EnvErrorKind::NotRunning),
        Just(EnvErrorKind::BadTask),
        Just(EnvErrorKind::Failed),
    ];
    let refusal = (any::<u64>(), error_kind, text())
        .prop_map(|(episode, kind, message)| AnyMessage::EnvRefusal(EnvRefusal { episode, kind, message }));
    prop_oneof![reset, started, act, step, refusal]
}

/// Any valid message of any kind.
pub fn any_message() -> impl Strategy<Value = AnyMessage> {
    prop_oneof![
        data_messages(),
        eval_messages(),
        checkpoint_messages(),
        fleet_messages(),
        rollout_messages(),
        env_messages()
    ]
}

/// One valid message per kind, deterministic (seeds for the mutation fuzzer and the corpus).
pub fn one_of_each() -> Vec<AnyMessage> {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]);
    let mut runner = TestRunner::new_with_rng(Config::default(), rng);
    let strategy = any_message();
    let mut found: std::collections::BTreeMap<Kind, AnyMessage> = Default::default();
    for _ in 0..100_000 {
        let msg = strategy.new_tree(&mut runner).unwrap().current();
        found.entry(msg.kind()).or_insert(msg);
        if found.len() == Kind::ALL.len() {
            break;
        }
    }
    assert_eq!(found.len(), Kind::ALL.len(), "strategy misses a kind");
    found.into_values().collect()
}
