//! `EnvClient` against scripted environment servers on loopback Zenoh: retries after silence,
//! refusals, another protocol version, replies over the client's limits or for another step,
//! and no server at all. Every failure must be its typed error, never a hang or a panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use navifleet_protocol::testkit::{self, loopback_pair};
use navifleet_protocol::*;
use zenoh::Wait;

fn keys() -> Keys {
    Keys::new(Deployment::new("env-client").unwrap())
}

fn cfg(env: &str) -> EnvClientConfig {
    EnvClientConfig {
        env: env.into(),
        reset_timeout_ms: 400,
        act_timeout_ms: 400,
        attempts: 3,
        retry_backoff_ms: 20,
        ..EnvClientConfig::default()
    }
}

fn image(w: u32, h: u32) -> EnvImage {
    EnvImage { encoding: ImageEncoding::Rgb8, width: w, height: h, data: vec![3; (w * h * 3) as usize] }
}

fn started(episode: u64, nodes: usize, side: u32) -> EnvStarted {
    EnvStarted {
        episode,
        map_id: "m".into(),
        world_id: "w".into(),
        action: EnvActionKind::Velocity,
        control_rate_hz: 4.0,
        max_v: 0.3,
        max_w: 0.4,
        map: vec![EnvMapNode { image: image(side, side), position: None }; nodes],
        goal_node: 0,
        goal_position: None,
        observation: EnvObservation { image: image(2, 2), pose: EnvPose { x: 0.0, y: 0.0, yaw: 0.0 }, time_s: 0.0 },
        info: vec![],
    }
}

fn task() -> EnvTask {
    EnvTask { scene: "s".into(), world_seed: 1, task: "t".into(), seed: 2 }
}

/// What a scripted server does with the n-th query (1-based) of a key: reply these bytes, or
/// say nothing.
type Script = Arc<dyn Fn(&str, u32, Option<Vec<u8>>) -> Option<Vec<u8>> + Send + Sync>;

struct Server {
    queries: Arc<AtomicU32>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

fn serve(session: &zenoh::Session, env: &str, script: Script) -> Server {
    let env = EnvId::new(env).unwrap();
    let queries = Arc::new(AtomicU32::new(0));
    let mut queryables = Vec::new();
    for key in [keys().env_reset(&env), keys().env_act(&env)] {
        let (script, count) = (script.clone(), queries.clone());
        let q = session
            .declare_queryable(key.clone())
            .callback(move |query| {
                let n = count.fetch_add(1, Ordering::SeqCst) + 1;
                let payload = query.payload().map(|p| p.to_bytes().into_owned());
                if let Some(reply) = script(&key, n, payload) {
                    query.reply(query.key_expr().clone(), reply).wait().unwrap();
                }
            })
            .wait()
            .unwrap();
        queryables.push(q);
    }
    Server { queries, _queryables: queryables }
}

/// Runs `f` with a client of `env` on a blocking thread (the client blocks, like its users).
async fn with_client<T: Send + 'static>(
    session: &zenoh::Session,
    config: EnvClientConfig,
    f: impl FnOnce(&mut EnvClient) -> T + Send + 'static,
) -> T {
    let session = session.clone();
    testkit::within(Duration::from_secs(30), "the client's calls", async move {
        tokio::task::spawn_blocking(move || {
            let mut client = EnvClient::new(&session, &keys(), &config).unwrap();
            if config.env != "nobody" {
                assert!(client.wait_for_server(Duration::from_secs(5)).unwrap(), "the server is visible");
            }
            f(&mut client)
        })
        .await
        .unwrap()
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silence_is_retried_and_steps_are_numbered() {
    let (a, b) = loopback_pair().await.unwrap();
    let seen = Arc::new(Mutex::new(Vec::<EnvAct>::new()));
    let log = seen.clone();
    let script: Script = Arc::new(move |key, n, payload| {
        let payload = payload?;
        if key.ends_with("/reset") {
            // The first reset goes unanswered: the client must ask again, same episode.
            let r: EnvReset = decode(&payload).unwrap();
            return (n > 1).then(|| encode(&started(r.episode, 2, 4)).unwrap());
        }
        let act: EnvAct = decode(&payload).unwrap();
        log.lock().unwrap().push(act);
        let step = EnvStep {
            episode: act.episode,
            step: act.step,
            observation: EnvObservation {
                image: image(2, 2),
                pose: EnvPose { x: 0.1, y: 0.0, yaw: 0.0 },
                time_s: 0.25,
            },
            collided: false,
            success: act.step == 2,
            done: (act.step == 2).then_some(EnvTermination::GoalReached),
            info: vec![],
        };
        Some(encode(&step).unwrap())
    });
    let server = serve(&a, "sim-a", script);
    let (first, second, after) = with_client(&b, cfg("sim-a"), |c| {
        let s = c.reset(task()).unwrap();
        assert_eq!(Some(s.episode), c.episode());
        let first = c.act(EnvAction::Velocity { v: 0.1, w: 0.0 }).unwrap();
        let second = c.act(EnvAction::Velocity { v: 0.2, w: 0.0 }).unwrap();
        (first, second, c.act(EnvAction::Velocity { v: 0.0, w: 0.0 }))
    })
    .await;
    assert_eq!((first.step, second.step, second.done), (1, 2, Some(EnvTermination::GoalReached)));
    assert!(matches!(after, Err(EnvError::NoEpisode { .. })), "{after:?}");
    let acts = seen.lock().unwrap().clone();
    assert_eq!(acts.iter().map(|a| a.step).collect::<Vec<_>>(), [1, 2]);
    assert_eq!(acts[1].action, EnvAction::Velocity { v: 0.2, w: 0.0 });
    assert_eq!(server.queries.load(Ordering::SeqCst), 4, "2 resets (one unanswered) + 2 acts");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_versions_limits_and_absence_are_typed_errors() {
    let (a, b) = loopback_pair().await.unwrap();
    let script: Script = Arc::new(|key, _, payload| {
        let r: EnvReset = decode(&payload?).unwrap();
        let reply = match key.rsplit('/').nth(1).unwrap() {
            "refuses" => {
                encode(&EnvRefusal { episode: r.episode, kind: EnvErrorKind::BadTask, message: "no world s".into() })
            }
            "newer" => {
                let mut bytes = encode(&started(r.episode, 1, 2)).unwrap();
                bytes[2] = 2; // a server of protocol v2
                Ok(bytes)
            }
            "huge" => encode(&started(r.episode, 1, 64)),
            "other" => encode(&started(r.episode.wrapping_add(1), 1, 2)),
            _ => encode(&started(r.episode, 600, 1)),
        };
        Some(reply.unwrap())
    });
    let servers: Vec<Server> =
        ["refuses", "newer", "huge", "other", "long"].iter().map(|e| serve(&a, e, script.clone())).collect();

    let e = with_client(&b, cfg("refuses"), |c| c.reset(task()).unwrap_err()).await;
    assert!(
        matches!(&e, EnvError::Refused { kind: EnvErrorKind::BadTask, message, .. } if message == "no world s"),
        "{e}"
    );
    assert_eq!(servers[0].queries.load(Ordering::SeqCst), 1, "a refusal is not retried");

    let e = with_client(&b, cfg("newer"), |c| c.reset(task()).unwrap_err()).await;
    let text = e.to_string() + &std::error::Error::source(&e).map(|s| s.to_string()).unwrap_or_default();
    assert!(text.contains("protocol v2") && text.contains("upgrade this node"), "{text}");

    let small = EnvClientConfig { max_image_pixels: 1000, ..cfg("huge") };
    let e = with_client(&b, small, |c| c.reset(task()).unwrap_err()).await;
    assert!(matches!(&e, EnvError::BadReply { reason, .. } if reason.contains("4096 pixels")), "{e}");

    let e = with_client(&b, cfg("other"), |c| c.reset(task()).unwrap_err()).await;
    assert!(matches!(&e, EnvError::BadReply { reason, .. } if reason.contains("answers episode")), "{e}");

    let e = with_client(&b, cfg("long"), |c| c.reset(task()).unwrap_err()).await;
    assert!(e.to_string().contains("600 nodes"), "{e}");

    let started_at = Instant::now();
    let (e, visible, act) = with_client(&b, cfg("nobody"), |c| {
        let visible = c.server_visible().unwrap();
        (c.reset(task()).unwrap_err(), visible, c.act(EnvAction::Waypoint { x: 0.0, y: 0.0 }))
    })
    .await;
    assert!(!visible);
    assert!(matches!(e, EnvError::NoReply { attempts: 3, .. }) && e.is_no_reply(), "{e}");
    assert!(e.to_string().contains("nf/env-client/env/nobody/reset"), "{e}");
    assert!(matches!(act, Err(EnvError::NoEpisode { .. })));
    assert!(started_at.elapsed() < Duration::from_secs(10), "bounded: {:?}", started_at.elapsed());
}
