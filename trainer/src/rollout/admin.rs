//! The admin endpoint on the wire: the client side ([`request`], what `navifleet-trainer rollout
//! ...` and `fleet status` call) and the daemon side's decoding of a query's payload
//! ([`decode_request`]), which turns anything malformed into a typed refusal to send back.
//!
//! The client first waits (within its timeout) for the daemon's queryable to be visible through
//! a querier's matching status: a freshly opened session connects and learns declarations in the
//! background, and a query sent before that would end with no reply although a daemon exists.
//! Since the query is sent only once something matches, a request is never sent twice.

use std::time::{Duration, Instant};

use navifleet_protocol::{AdminErrorKind, Keys, RolloutReply, RolloutRequest, TrafficClass, decode, encode};
use zenoh::query::ConsolidationMode;

use super::error::{Result, RolloutError};

/// How often the client re-checks whether a daemon's queryable is visible.
const MATCH_POLL: Duration = Duration::from_millis(20);

/// Sends `request` to the rollout daemon of `keys`' deployment and returns its reply, or
/// [`RolloutError::NoDaemon`] when none answers within `timeout`.
pub async fn request(
    session: &zenoh::Session,
    keys: &Keys,
    request: &RolloutRequest,
    timeout: Duration,
) -> Result<RolloutReply> {
    let key = keys.rollout_admin();
    let payload = encode(request)?;
    let started = Instant::now();
    let no_daemon = || RolloutError::NoDaemon { key: key.clone(), waited_ms: started.elapsed().as_millis() as u64 };
    let zerr =
        |op: &'static str| move |e: zenoh::Error| RolloutError::Protocol(navifleet_protocol::Error::zenoh(op, e));
    let querier = TrafficClass::Control
        .apply(session.declare_querier(key.clone()))
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zerr("declare admin querier"))?;
    while !querier.matching_status().await.map_err(zerr("admin querier matching status"))?.matching() {
        if started.elapsed() >= timeout {
            return Err(no_daemon());
        }
        tokio::time::sleep(MATCH_POLL).await;
    }
    let replies = querier.get().payload(payload).await.map_err(zerr("send admin request"))?;
    let left = timeout.saturating_sub(started.elapsed()) + Duration::from_millis(500);
    let reply = match tokio::time::timeout(left, replies.recv_async()).await {
        Ok(Ok(reply)) => reply,
        Ok(Err(_)) | Err(_) => return Err(no_daemon()),
    };
    let bad = |reason: String| RolloutError::BadReply { key: key.clone(), reason };
    match reply.result() {
        Ok(sample) => decode::<RolloutReply>(&sample.payload().to_bytes()).map_err(|e| bad(e.to_string())),
        Err(err) => Err(bad(format!("error reply: {}", String::from_utf8_lossy(&err.payload().to_bytes())))),
    }
}

/// The request in a query's payload, or the refusal to send back when there is none or it
/// does not decode (wrong kind, newer protocol, broken invariants: the decoder says which).
pub fn decode_request(payload: Option<&[u8]>) -> std::result::Result<RolloutRequest, RolloutReply> {
    let refuse = |message: String| {
        tracing::warn!("refusing a malformed admin request: {message}");
        RolloutReply::Failed { kind: AdminErrorKind::BadRequest, message }
    };
    match payload {
        None => Err(refuse("the query carries no RolloutRequest payload".into())),
        Some(bytes) => decode::<RolloutRequest>(bytes).map_err(|e| refuse(format!("cannot decode the request: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use navifleet_protocol::{RolloutCommand, encode};

    use super::*;

    #[test]
    fn malformed_payloads_are_typed_refusals() {
        let ok = RolloutRequest { command: RolloutCommand::Fleet };
        assert_eq!(decode_request(Some(&encode(&ok).unwrap())).unwrap(), ok);
        for bad in [None, Some(&b"garbage"[..])] {
            match decode_request(bad) {
                Err(RolloutReply::Failed { kind: AdminErrorKind::BadRequest, message }) => assert!(!message.is_empty()),
                other => panic!("{other:?}"),
            }
        }
        let mut bytes = encode(&ok).unwrap();
        bytes[2] = 9; // a protocol version this build does not speak
        let Err(RolloutReply::Failed { message, .. }) = decode_request(Some(&bytes)) else { panic!() };
        assert!(message.contains("protocol v9"), "{message}");
    }
}
