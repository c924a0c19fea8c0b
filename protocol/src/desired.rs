//! Desired state on the wire, both ends: [`DesiredPublisher`] (the rollout controller, one per
//! robot on `fleet/desired/<robot>`) and [`watch_desired`] (the robot's agent).
//!
//! The publisher keeps the last sample in a one-sample cache and announces itself (publisher
//! detection); the watcher asks for history, including from publishers that appear later
//! (late-publisher detection). So a robot that boots, or a controller that restarts, converges
//! on the newest desired state without either side polling. A sporadic heartbeat lets a live
//! watcher notice and recover a sample it missed. Ordering is the message's `seq`: an agent
//! acts only on a `seq` newer than the one it has.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::mpsc;
use zenoh_ext::{
    AdvancedPublisher, AdvancedPublisherBuilderExt, AdvancedSubscriber, AdvancedSubscriberBuilderExt, CacheConfig,
    HistoryConfig, MissDetectionConfig, RecoveryConfig,
};

use crate::error::{Error, Result};
use crate::ids::RobotId;
use crate::keys::Keys;
use crate::messages::FleetDesired;
use crate::traffic::TrafficClass;

/// Desired states kept for late subscribers: only the newest matters.
pub const DESIRED_HISTORY: usize = 1;
/// Sporadic heartbeat of a desired-state publisher.
pub const DESIRED_HEARTBEAT: Duration = Duration::from_secs(1);
/// Decoded desired states a [`DesiredWatcher`] buffers before dropping new ones.
pub const DESIRED_BUFFER: usize = 16;

/// The controller's publisher of one robot's desired state (undeclared on drop).
pub struct DesiredPublisher {
    robot: RobotId,
    publisher: AdvancedPublisher<'static>,
}

impl std::fmt::Debug for DesiredPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DesiredPublisher").field("robot", &self.robot).finish_non_exhaustive()
    }
}

impl DesiredPublisher {
    /// Declares the publisher on `keys.desired(robot)`.
    pub async fn declare(session: &zenoh::Session, keys: &Keys, robot: &RobotId) -> Result<Self> {
        let publisher = TrafficClass::Control
            .apply(session.declare_publisher(keys.desired(robot)))
            .cache(CacheConfig::default().max_samples(DESIRED_HISTORY))
            .sample_miss_detection(MissDetectionConfig::default().sporadic_heartbeat(DESIRED_HEARTBEAT))
            .publisher_detection()
            .await
            .map_err(|e| Error::zenoh(format!("declare the desired-state publisher of {robot}"), e))?;
        Ok(Self { robot: robot.clone(), publisher })
    }

    /// Publishes `desired` (which must be for this publisher's robot).
    pub async fn put(&self, desired: &FleetDesired) -> Result<()> {
        if desired.robot != self.robot {
            let reason = format!("is for {}, this publisher is {}'s", desired.robot, self.robot);
            return Err(crate::messages::invalid(crate::Kind::FleetDesired, "robot", reason));
        }
        let payload = crate::encode(desired)?;
        self.publisher
            .put(payload)
            .await
            .map_err(|e| Error::zenoh(format!("publish desired state of {}", self.robot), e))
    }
}

/// Receives one robot's decoded desired states (see [`watch_desired`]); dropping it undeclares
/// the subscriber.
pub struct DesiredWatcher {
    rx: mpsc::Receiver<FleetDesired>,
    malformed: Arc<AtomicU64>,
    _subscriber: AdvancedSubscriber<()>,
}

impl std::fmt::Debug for DesiredWatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DesiredWatcher").field("malformed", &self.malformed()).finish_non_exhaustive()
    }
}

impl DesiredWatcher {
    /// The next desired state (history first); `None` once the session closes.
    pub async fn next(&mut self) -> Option<FleetDesired> {
        self.rx.recv().await
    }

    /// A desired state if one is buffered, without waiting.
    pub fn try_next(&mut self) -> Option<FleetDesired> {
        self.rx.try_recv().ok()
    }

    /// Samples dropped because they were not a valid desired state for this robot.
    pub fn malformed(&self) -> u64 {
        self.malformed.load(Ordering::Relaxed)
    }
}

/// Subscribes to `keys.desired(robot)` with history (late publishers included) and recovery.
/// Samples that do not decode as a [`FleetDesired`] for `robot` are dropped with a log line and
/// counted.
pub async fn watch_desired(session: &zenoh::Session, keys: &Keys, robot: &RobotId) -> Result<DesiredWatcher> {
    let (tx, rx) = mpsc::channel(DESIRED_BUFFER);
    let malformed = Arc::new(AtomicU64::new(0));
    let (bad, me) = (malformed.clone(), robot.clone());
    let subscriber = session
        .declare_subscriber(keys.desired(robot))
        .history(HistoryConfig::default().detect_late_publishers().max_samples(DESIRED_HISTORY))
        .recovery(RecoveryConfig::default().heartbeat())
        .subscriber_detection()
        .callback(move |sample| match crate::decode::<FleetDesired>(&sample.payload().to_bytes()) {
            Ok(d) if d.robot == me => {
                if tx.try_send(d).is_err() {
                    tracing::warn!(robot = %me, "desired state dropped: the watcher is not reading");
                }
            }
            Ok(d) => {
                bad.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(robot = %me, other = %d.robot, "dropping a desired state addressed to another robot");
            }
            Err(error) => {
                bad.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(key = %sample.key_expr(), %error, "dropping a malformed desired state");
            }
        })
        .await
        .map_err(|e| Error::zenoh(format!("subscribe to the desired state of {robot}"), e))?;
    Ok(DesiredWatcher { rx, malformed, _subscriber: subscriber })
}
