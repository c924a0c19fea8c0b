//! Each envelope failure maps to its own typed error.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

mod common;

use navifleet_protocol::*;

fn credit() -> Vec<u8> {
    encode(&Credit { incarnation: 1, trainer: 9, lease: Some(3), granted: 64 }).unwrap()
}

fn header(kind: u16, body_len: u32) -> Vec<u8> {
    let mut b = MAGIC.to_vec();
    b.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    b.extend_from_slice(&kind.to_le_bytes());
    b.extend_from_slice(&body_len.to_le_bytes());
    b
}

#[test]
fn layout_is_as_documented() {
    let b = credit();
    assert_eq!(&b[..2], b"NF");
    assert_eq!(u16::from_le_bytes([b[2], b[3]]), 1);
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), Kind::Credit as u16);
    assert_eq!(u32::from_le_bytes([b[6], b[7], b[8], b[9]]) as usize, b.len() - HEADER_LEN);
}

#[test]
fn bad_magic() {
    let mut b = credit();
    b[0] = b'X';
    assert!(matches!(decode::<Credit>(&b), Err(Error::BadMagic { got: [b'X', b'F'] })));
    assert!(matches!(decode::<Credit>(b"{\"json\":1}"), Err(Error::BadMagic { .. })));
}

#[test]
fn version_mismatch_says_who_to_upgrade() {
    let mut b = credit();
    b[2..4].copy_from_slice(&3u16.to_le_bytes());
    let err = decode::<Credit>(&b).unwrap_err();
    assert!(matches!(err, Error::UnsupportedVersion { got: 3, supported: 1 }));
    assert_eq!(err.to_string(), "peer speaks navifleet protocol v3, this build supports v1: upgrade this node");
    b[2..4].copy_from_slice(&0u16.to_le_bytes());
    assert!(decode::<Credit>(&b).unwrap_err().to_string().ends_with("upgrade the peer"));
    // Reported from the first 4 bytes already.
    assert!(matches!(decode::<Credit>(&b[..4]), Err(Error::UnsupportedVersion { .. })));
}

#[test]
fn unknown_kind_and_kind_mismatch() {
    let mut b = credit();
    b[4..6].copy_from_slice(&0x7777u16.to_le_bytes());
    assert!(matches!(decode::<Credit>(&b), Err(Error::UnknownKind { code: 0x7777 })));
    let revoke = encode(&LeaseRevoke { lease: 1, reason: "x".into() }).unwrap();
    let err = decode::<Credit>(&revoke).unwrap_err();
    assert!(matches!(err, Error::KindMismatch { expected: "Credit", got: "LeaseRevoke" }), "{err}");
}

#[test]
fn too_large_is_refused_from_the_header_alone() {
    // A control kind declaring 1 MiB: refused with only the 10 header bytes present.
    let b = header(Kind::Credit as u16, 1 << 20);
    let err = decode::<Credit>(&b).unwrap_err();
    assert!(matches!(err, Error::TooLarge { kind: "Credit", len: 1048576, limit: 65536 }), "{err}");
    let b = header(Kind::SampleBatch as u16, (64 << 20) + 1);
    assert!(matches!(decode::<SampleBatch>(&b), Err(Error::TooLarge { limit: 67108864, .. })));
    // Within the limit but absent: truncated, not an allocation.
    let b = header(Kind::SampleBatch as u16, 64 << 20);
    assert!(matches!(decode::<SampleBatch>(&b), Err(Error::Truncated { need, have: 10 }) if need == 10 + (64 << 20)));
}

#[test]
fn encoder_refuses_oversized_messages() {
    let shard = ShardInfo {
        shard: ShardId::from_content_hash(&[1; 32]),
        samples: 1,
        content_hash: [2; 32],
        episode: "e".repeat(64),
        bytes: 1,
    };
    let msg = ShardAnnouncement {
        worker: WorkerId::new("w").unwrap(),
        incarnation: 0,
        seq: 0,
        sample_config: [0; 32],
        shards: vec![shard; 40_000],
    };
    let err = encode(&msg).unwrap_err();
    assert!(matches!(err, Error::TooLarge { kind: "ShardAnnouncement", limit: 4194304, .. }), "{err}");
}

#[test]
fn every_valid_message_size_decodes() {
    // Decoded values occupy more memory than their encoding (varints become u64, a 1-byte
    // length a String): an allocation limit at the body's own size refused a valid announcement
    // of 36 shards. Every count up to 600 (and so every tier boundary up to 64 KiB) must pass.
    for n in 1..=600u32 {
        let shards = (0..n)
            .map(|i| ShardInfo {
                shard: ShardId::from_content_hash(&[(i % 251) as u8; 32]),
                samples: 40 + i % 7,
                content_hash: [(i % 13) as u8; 32],
                episode: format!("robot-{}/ep-{i:06}-0123456789abcdef", i % 3),
                bytes: 250_000 + u64::from(i),
            })
            .collect();
        let msg = ShardAnnouncement {
            worker: WorkerId::new("worker-1").unwrap(),
            incarnation: 3,
            seq: u64::from(n),
            sample_config: [7; 32],
            shards,
        };
        let bytes = encode(&msg).unwrap();
        let back: ShardAnnouncement =
            decode(&bytes).unwrap_or_else(|e| panic!("{n} shards ({} bytes) refused: {e}", bytes.len()));
        assert_eq!(back, msg);
    }
}

#[test]
fn nested_lengths_cannot_allocate_beyond_the_body() {
    // A Chunk whose byte-vector length prefix claims 60 MiB inside a tiny body.
    let id = CheckpointId::from_sha256(&[9; 32]);
    let mut body = vec![64u8];
    body.extend_from_slice(id.as_str().as_bytes());
    body.push(0); // index
    body.push(0xfc); // bincode varint: u32 follows
    body.extend_from_slice(&(60u32 << 20).to_le_bytes());
    let mut b = header(Kind::Chunk as u16, body.len() as u32);
    b.extend_from_slice(&body);
    let err = decode::<Chunk>(&b).unwrap_err();
    assert!(matches!(err, Error::Malformed { kind: "Chunk", .. }), "{err}");
}

#[test]
fn trailing_bytes_are_malformed() {
    let mut b = credit();
    b.push(0);
    assert!(matches!(decode::<Credit>(&b), Err(Error::Malformed { .. })));
    // A body longer than its message.
    let mut b = credit();
    b.push(0);
    let len = (b.len() - HEADER_LEN) as u32;
    b[6..10].copy_from_slice(&len.to_le_bytes());
    assert!(matches!(decode::<Credit>(&b), Err(Error::Malformed { .. })));
}

#[test]
fn sample_shapes_are_checked_on_both_sides() {
    let AnyMessage::SampleBatch(mut batch) =
        common::one_of_each().into_iter().find(|m| m.kind() == Kind::SampleBatch).unwrap()
    else {
        unreachable!()
    };
    batch.samples[0].goal.pop();
    let err = encode(&batch).unwrap_err();
    assert!(matches!(&err, Error::Invalid { field, .. } if field == "samples[0].goal"), "{err}");
    batch.samples[0].goal.push(0);
    // An empty goal is the in-batch-negative marker: allowed only on a negative.
    let goal = std::mem::take(&mut batch.samples[0].goal);
    batch.samples[0].goal_is_negative = false;
    assert!(matches!(encode(&batch), Err(Error::Invalid { field, .. }) if field == "samples[0].goal"));
    batch.samples[0].goal_is_negative = true;
    encode(&batch).unwrap();
    batch.samples[0].goal = goal;
    batch.samples[0].height = 2000;
    assert!(matches!(encode(&batch), Err(Error::Invalid { field, .. }) if field == "samples[0].height"));
}

#[test]
fn ids_in_bodies_are_validated() {
    // A ChunkRequest whose checkpoint id contains a wildcard.
    let mut body = vec![1u8, b'*', 0];
    let mut b = header(Kind::ChunkRequest as u16, body.len() as u32);
    b.append(&mut body);
    assert!(matches!(decode::<ChunkRequest>(&b), Err(Error::Malformed { .. })));
}

#[test]
fn manifest_signing_bytes_exclude_the_signature() {
    let AnyMessage::CheckpointManifest(mut m) =
        common::one_of_each().into_iter().find(|m| m.kind() == Kind::CheckpointManifest).unwrap()
    else {
        unreachable!()
    };
    let before = m.signing_bytes().unwrap();
    assert!(before.starts_with(MANIFEST_SIGNING_DOMAIN));
    m.signature = [0xee; 64];
    assert_eq!(m.signing_bytes().unwrap(), before);
    m.content.step += 1;
    assert_ne!(m.signing_bytes().unwrap(), before);
}

#[test]
fn manifest_chunk_list_must_match_sizes() {
    let AnyMessage::CheckpointManifest(mut m) =
        common::one_of_each().into_iter().find(|m| m.kind() == Kind::CheckpointManifest).unwrap()
    else {
        unreachable!()
    };
    m.content.chunk_sha256.push([0; 32]);
    assert!(matches!(encode(&m), Err(Error::Invalid { field, .. }) if field == "content.chunk_sha256"));
}
