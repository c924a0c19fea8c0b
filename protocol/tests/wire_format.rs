//! docs/protocol.md against the bytes the codec really writes.
//!
//! * Every hex example in the page (a fenced block introduced by `<!-- wire-example: NAME -->`)
//!   is exactly `encode` of the message this file builds for NAME, decodes back to it, and every
//!   example the page has is checked here (and the other way round).
//! * The byte rules the page states for bincode 2 `config::standard()` through serde (varint
//!   tiers, zig-zag-free unsigned fields, `Option` tags, enum indices, strings, `serde_bytes`
//!   arrays with a length prefix, fixed arrays without one, the flat chunk-hash list, floats) are
//!   checked field by field on real messages.
//! * The envelope rules (header layout, the order of the reader's checks, size classes, trailing
//!   bytes), the kind table and the signing bytes of a manifest are checked against the page.
//!
//! `NAVIFLEET_PRINT_WIRE_EXAMPLES=1 cargo test -p navifleet-protocol --test wire_format -- --nocapture`
//! prints every example's bytes, 16 per line, for writing the page.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use navifleet_protocol::transfer::{TrainerKey, TrustedKeys};
use navifleet_protocol::*;
use sha2::{Digest, Sha256};

const DOC: &str = include_str!("../../docs/protocol.md");

/// The checkpoint id every example uses: sha256 of the example blob.
const BLOB: &[u8] = b"navifleet example weights";

fn blob_id() -> CheckpointId {
    CheckpointId::new(hex::encode(Sha256::digest(BLOB))).unwrap()
}

fn robot() -> RobotId {
    RobotId::new("r7").unwrap()
}

/// The signed manifest of [`BLOB`]: one chunk, signed by the key with seed `[7; 32]`
/// (ed25519 signatures are deterministic, so the bytes are fixed).
fn example_manifest() -> CheckpointManifest {
    let content = ManifestContent {
        format_version: CHECKPOINT_FORMAT_VERSION,
        id: blob_id(),
        parent: None,
        model_config_json: "{}".into(),
        action_stats: WireActionStats { min: [-1.0, -2.0], max: [1.0, 2.0] },
        prior: WirePrior::Gaussian,
        step: 200,
        epoch: 1,
        loader_cursor: Vec::new(),
        eval: None,
        chunk_size: 1 << 20,
        total_size: BLOB.len() as u64,
        chunk_sha256: vec![Sha256::digest(BLOB).into()],
        created_at_ms: 1_700_000_000_000,
        signer: [0; 32],
    };
    TrainerKey::from_seed(&[7; 32]).sign(content).unwrap()
}

/// Every example the page shows, by name.
fn examples() -> BTreeMap<&'static str, AnyMessage> {
    let mut m = BTreeMap::new();
    m.insert("credit", AnyMessage::Credit(Credit { incarnation: 7, trainer: 300, lease: Some(42), granted: 65_536 }));
    m.insert(
        "lease-failed",
        AnyMessage::LeaseFailed(LeaseFailed {
            lease: 9,
            worker: WorkerId::new("w1").unwrap(),
            reason: "disk full".into(),
            retryable: false,
        }),
    );
    m.insert("chunk-request", AnyMessage::ChunkRequest(ChunkRequest { checkpoint: blob_id(), index: 0 }));
    m.insert("chunk", AnyMessage::Chunk(Chunk { checkpoint: blob_id(), index: 0, bytes: BLOB.to_vec() }));
    m.insert(
        "fleet-desired",
        AnyMessage::FleetDesired(FleetDesired {
            robot: robot(),
            seq: 1_700_000_000_000,
            checkpoint: blob_id(),
            rollout: RolloutId::new("ro-1").unwrap(),
            stage: RolloutStage::Wave(25),
            swap: SwapPolicy::BetweenEpisodes,
        }),
    );
    m.insert(
        "episode-ack",
        AnyMessage::EpisodeAck(EpisodeAck {
            robot: robot(),
            episode: EpisodeId::new("r7-1700000000000-0").unwrap(),
            sha256: std::array::from_fn(|i| i as u8),
        }),
    );
    m.insert(
        "rollout-status",
        AnyMessage::RolloutRequest(RolloutRequest { command: RolloutCommand::Status { rollout: None } }),
    );
    m.insert("manifest", AnyMessage::CheckpointManifest(example_manifest()));
    m
}

/// The page's examples: name → bytes. A line of a block is hex bytes, optionally followed by
/// `#` and a comment; any other token is an error (a typo in the page fails here).
fn doc_examples() -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut lines = DOC.lines().enumerate();
    while let Some((n, line)) = lines.next() {
        let Some(name) = line.trim().strip_prefix("<!-- wire-example: ").and_then(|l| l.strip_suffix(" -->")) else {
            continue;
        };
        let (_, fence) = lines.next().unwrap_or_else(|| panic!("line {}: example {name} has no block", n + 1));
        assert_eq!(fence.trim(), "```text", "line {}: example {name} must be followed by ```text", n + 2);
        let mut bytes = Vec::new();
        for (m, l) in lines.by_ref() {
            if l.trim() == "```" {
                break;
            }
            let hex_part = l.split('#').next().unwrap();
            for token in hex_part.split_whitespace() {
                let ok = token.len() == 2 && token.bytes().all(|b| b.is_ascii_hexdigit());
                assert!(ok, "line {} of docs/protocol.md: {token:?} in example {name} is not a hex byte", m + 1);
                bytes.push(u8::from_str_radix(token, 16).unwrap());
            }
        }
        assert!(out.insert(name.to_owned(), bytes).is_none(), "example {name} appears twice");
    }
    out
}

fn hex_lines(bytes: &[u8]) -> String {
    bytes
        .chunks(16)
        .map(|c| c.iter().map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" "))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn every_hex_example_in_the_page_is_what_encode_writes() {
    let built = examples();
    if std::env::var_os("NAVIFLEET_PRINT_WIRE_EXAMPLES").is_some() {
        for (name, msg) in &built {
            println!("<!-- wire-example: {name} -->\n{}\n", hex_lines(&msg.encode().unwrap()));
        }
    }
    let doc = doc_examples();
    let doc_names: Vec<&str> = doc.keys().map(String::as_str).collect();
    let built_names: Vec<&str> = built.keys().copied().collect();
    assert_eq!(doc_names, built_names, "the page's examples and this test's must be the same set");
    for (name, msg) in &built {
        let want = msg.encode().unwrap();
        let got = &doc[*name];
        assert_eq!(
            hex_lines(got),
            hex_lines(&want),
            "example {name}: the page (left) is not what encode writes (right)"
        );
        assert_eq!(&decode_any(got).unwrap(), msg, "example {name} decodes to its message");
    }
}

// ---- the envelope -------------------------------------------------------------------------------

#[test]
fn the_header_is_magic_version_kind_and_body_length() {
    let msg = Credit { incarnation: 7, trainer: 300, lease: Some(42), granted: 65_536 };
    let bytes = encode(&msg).unwrap();
    // The page's §2 example: the header of this 11-byte Credit.
    assert_eq!(hex::encode(&bytes[..HEADER_LEN]), "4e46010005010b000000");
    assert_eq!(HEADER_LEN, 10);
    assert_eq!(&bytes[0..2], b"NF");
    assert_eq!(u16::from_le_bytes([bytes[2], bytes[3]]), PROTOCOL_VERSION);
    assert_eq!(PROTOCOL_VERSION, 1);
    assert_eq!(u16::from_le_bytes([bytes[4], bytes[5]]), 0x0105);
    assert_eq!(u32::from_le_bytes(bytes[6..10].try_into().unwrap()) as usize, bytes.len() - HEADER_LEN);
}

#[test]
fn the_reader_checks_in_the_order_the_page_states() {
    let good = encode(&Credit { incarnation: 1, trainer: 2, lease: None, granted: 3 }).unwrap();
    // 1. magic, even on a 2-byte prefix.
    assert!(matches!(decode::<Credit>(b"XX"), Err(Error::BadMagic { .. })));
    // 2. version, before the kind.
    let mut v = good.clone();
    v[2] = 2;
    v[4] = 0xff;
    assert!(matches!(decode::<Credit>(&v), Err(Error::UnsupportedVersion { got: 2, supported: 1 })));
    // 3. the kind: known, then the expected one.
    let mut k = good.clone();
    k[4..6].copy_from_slice(&0x0999u16.to_le_bytes());
    assert!(matches!(decode::<Credit>(&k), Err(Error::UnknownKind { code: 0x0999 })));
    assert!(matches!(decode::<LeaseDone>(&good), Err(Error::KindMismatch { .. })));
    // 4. the declared length against the class limit, on the 10 header bytes alone.
    let mut big = good[..HEADER_LEN].to_vec();
    big[6..10].copy_from_slice(&((64u32 << 10) + 1).to_le_bytes());
    assert!(matches!(peek_header(&big), Err(Error::TooLarge { limit: 65_536, .. })));
    assert!(matches!(decode::<Credit>(&big), Err(Error::TooLarge { .. })));
    // 5. the whole body, then no trailing bytes.
    assert!(matches!(decode::<Credit>(&good[..good.len() - 1]), Err(Error::Truncated { .. })));
    assert!(matches!(decode::<Credit>(&good[..4]), Err(Error::Truncated { need: 10, have: 4 })));
    let mut trailing = good.clone();
    trailing.push(0);
    assert!(matches!(decode::<Credit>(&trailing), Err(Error::Malformed { .. })));
    // 6. a body the message ends before its declared length is malformed too.
    let mut short = good.clone();
    short.push(0);
    let n = (short.len() - HEADER_LEN) as u32;
    short[6..10].copy_from_slice(&n.to_le_bytes());
    assert!(matches!(decode::<Credit>(&short), Err(Error::Malformed { .. })));
    // 7. validation, on both ends.
    let bad = LeaseGrant {
        lease: 1,
        incarnation: 1,
        epoch: 0,
        shard: ShardId::new("s").unwrap(),
        indices: vec![3, 3],
        deadline_ms: 1,
        seed: 0,
        max_batch_samples: 1,
    };
    assert!(matches!(encode(&bad), Err(Error::Invalid { .. })));
}

#[test]
fn the_kind_table_of_the_page_is_the_codes_table() {
    // Rows like "| `0x0105` | `Credit` | Control | data |".
    let mut rows = BTreeMap::new();
    for line in DOC.lines() {
        let cells: Vec<&str> = line.split('|').map(|c| c.trim().trim_matches('`')).collect();
        if cells.len() == 6 && cells[1].starts_with("0x0") && cells[1].len() == 6 {
            let code = u16::from_str_radix(&cells[1][2..], 16).unwrap();
            rows.insert(code, (cells[2].to_owned(), cells[3].to_owned()));
        }
    }
    assert_eq!(rows.len(), Kind::ALL.len(), "the page's kind table has {} rows", rows.len());
    for kind in Kind::ALL {
        let (name, class) = &rows[&(*kind as u16)];
        assert_eq!(name, kind.name(), "code 0x{:04x}", *kind as u16);
        assert_eq!(class, &format!("{:?}", kind.size_class()), "class of {name}");
    }
    assert_eq!(SizeClass::Control.limit(), 65_536);
    assert_eq!(SizeClass::Document.limit(), 4_194_304);
    assert_eq!(SizeClass::Bulk.limit(), 67_108_864);
}

#[test]
fn every_key_family_is_in_the_page() {
    for family in keys::FAMILIES {
        assert!(
            DOC.contains(&format!("`{}`", family.template)),
            "docs/protocol.md lacks the family {}",
            family.template
        );
    }
}

// ---- bincode rules, on real messages ------------------------------------------------------------

fn body<T: Message>(msg: &T) -> Vec<u8> {
    encode(msg).unwrap()[HEADER_LEN..].to_vec()
}

#[test]
fn unsigned_integers_are_varints_with_251_252_253_markers() {
    let granted = |g: u64| body(&Credit { incarnation: 0, trainer: 0, lease: None, granted: g })[3..].to_vec();
    let cases: [(u64, &str); 8] = [
        (0, "00"),
        (250, "fa"),
        (251, "fbfb00"),
        (65_535, "fbffff"),
        (65_536, "fc00000100"),
        (u32::MAX as u64, "fcffffffff"),
        (1 << 32, "fd0000000001000000"),
        (u64::MAX, "fdffffffffffffffff"),
    ];
    for (value, want) in cases {
        assert_eq!(hex::encode(granted(value)), want, "u64 {value}");
    }
    // u32 the same way (ChunkRequest.index follows the 65-byte id string).
    let index = |i: u32| body(&ChunkRequest { checkpoint: blob_id(), index: i })[65..].to_vec();
    assert_eq!(hex::encode(index(250)), "fa");
    assert_eq!(hex::encode(index(251)), "fbfb00");
    assert_eq!(hex::encode(index(u32::MAX)), "fcffffffff");
    // A wider form than needed (5 as fb 05 00) is what NON_MINIMAL says the reader does with it.
    let mut wide = encode(&Credit { incarnation: 0, trainer: 0, lease: None, granted: 0 }).unwrap();
    wide.truncate(HEADER_LEN + 3);
    wide.extend_from_slice(&[0xfb, 0x05, 0x00]);
    wide[6..10].copy_from_slice(&6u32.to_le_bytes());
    let read = decode::<Credit>(&wide);
    if NON_MINIMAL_VARINTS_ACCEPTED {
        assert_eq!(read.unwrap().granted, 5);
    } else {
        assert!(matches!(read, Err(Error::Malformed { .. })), "{read:?}");
    }
}

/// What docs/protocol.md states about a varint written wider than needed.
const NON_MINIMAL_VARINTS_ACCEPTED: bool = true;

#[test]
fn options_enums_strings_and_bools() {
    // Option: 00 = None, 01 + value = Some.
    assert_eq!(hex::encode(body(&Credit { incarnation: 1, trainer: 2, lease: None, granted: 3 })), "01020003");
    assert_eq!(hex::encode(body(&Credit { incarnation: 1, trainer: 2, lease: Some(5), granted: 3 })), "0102010503");
    // Enums: the variant index as a varint, then the variant's fields.
    let desired = |stage, swap| {
        let b = body(&FleetDesired {
            robot: robot(),
            seq: 1,
            checkpoint: blob_id(),
            rollout: RolloutId::new("x").unwrap(),
            stage,
            swap,
        });
        hex::encode(&b[b.len() - 3..])
    };
    // The last bytes: the rollout id's last byte 'x' (0x78), then stage, then swap.
    assert_eq!(desired(RolloutStage::Canary, SwapPolicy::NextTick), "780000");
    assert_eq!(desired(RolloutStage::Wave(7), SwapPolicy::StageOnly), "010702"); // Wave = 1, then its u32
    assert_eq!(desired(RolloutStage::Full, SwapPolicy::BetweenEpisodes), "780201");
    assert_eq!(desired(RolloutStage::Rollback, SwapPolicy::BetweenEpisodes), "780301");
    assert_eq!(hex::encode(body(&RolloutRequest { command: RolloutCommand::Fleet })), "08");
    let status = body(&RolloutRequest { command: RolloutCommand::Status { rollout: RolloutId::new("ab").ok() } });
    assert_eq!(hex::encode(status), "0101026162");
    // Strings: varint byte length, then UTF-8.
    let reason = |r: &str| body(&LeaseRevoke { lease: 0, reason: r.into() })[1..].to_vec();
    assert_eq!(hex::encode(reason("")), "00");
    assert_eq!(hex::encode(reason("ok")), "026f6b");
    let long = "é".repeat(150); // 300 bytes
    let b = reason(&long);
    assert_eq!(hex::encode(&b[..3]), "fb2c01");
    assert_eq!(b.len(), 3 + 300);
    // bool: one byte, 0 or 1; anything else fails to decode.
    let failed = LeaseFailed { lease: 1, worker: WorkerId::new("w").unwrap(), reason: String::new(), retryable: true };
    let mut bytes = encode(&failed).unwrap();
    assert_eq!(*bytes.last().unwrap(), 1);
    *bytes.last_mut().unwrap() = 2;
    assert!(matches!(decode::<LeaseFailed>(&bytes), Err(Error::Malformed { .. })));
    // Invalid UTF-8 in a string fails to decode.
    let mut bytes = encode(&LeaseRevoke { lease: 0, reason: "ab".into() }).unwrap();
    let n = bytes.len();
    bytes[n - 1] = 0xff;
    assert!(matches!(decode::<LeaseRevoke>(&bytes), Err(Error::Malformed { .. })));
    // An id is a string whose segment rule is checked on decode: a bad one is Malformed.
    let ok = encode(&EpisodeAck { robot: robot(), episode: EpisodeId::new("e").unwrap(), sha256: [0; 32] }).unwrap();
    let mut bad_id = ok.clone();
    bad_id[HEADER_LEN + 1] = b'*'; // "r7" -> "*7"
    let e = decode::<EpisodeAck>(&bad_id);
    assert!(matches!(&e, Err(Error::Malformed { reason, .. }) if reason.contains("robot id")), "{e:?}");
}

#[test]
fn byte_arrays_vectors_and_floats() {
    // [u8; 32] with serde_bytes: a one-byte length 0x20, then the bytes.
    let ack = EpisodeAck { robot: robot(), episode: EpisodeId::new("e").unwrap(), sha256: [0xab; 32] };
    let b = body(&ack);
    assert_eq!(hex::encode(&b[..5]), "0272370165"); // "r7", "e"
    assert_eq!(b[5], 0x20);
    assert_eq!(&b[6..], &[0xab; 32]);
    // A length other than 32 fails to decode.
    let mut bytes = encode(&ack).unwrap();
    bytes[HEADER_LEN + 5] = 0x1f;
    bytes.pop();
    let n = (bytes.len() - HEADER_LEN) as u32;
    bytes[6..10].copy_from_slice(&n.to_le_bytes());
    assert!(matches!(decode::<EpisodeAck>(&bytes), Err(Error::Malformed { .. })));
    // A plain [u8; 32] (no serde_bytes) would have no prefix: none is on the wire, but the
    // page says so, so it is pinned here.
    let plain = bincode::serde::encode_to_vec([0u8; 32], bincode::config::standard()).unwrap();
    assert_eq!(plain.len(), 32);
    // Vec<u8> with serde_bytes and a plain Vec<u8> are the same bytes.
    let as_bytes =
        bincode::serde::encode_to_vec(serde_bytes::Bytes::new(&[1, 2, 3]), bincode::config::standard()).unwrap();
    let as_seq = bincode::serde::encode_to_vec(vec![1u8, 2, 3], bincode::config::standard()).unwrap();
    assert_eq!(as_bytes, as_seq);
    assert_eq!(hex::encode(as_bytes), "03010203");

    // Fixed arrays ([f64; 2], [f32; 2]) have no prefix; floats are IEEE 754 little-endian.
    let m = example_manifest();
    let c = bincode::serde::encode_to_vec(&m.content, bincode::config::standard()).unwrap();
    let stats_at = 1 + 65 + 1 + 3; // format_version, id, parent None, "{}"
    let mut want = Vec::new();
    for v in [-1.0f64, -2.0, 1.0, 2.0] {
        want.extend_from_slice(&v.to_le_bytes());
    }
    assert_eq!(&c[stats_at..stats_at + 32], &want[..]);
    // The EvalResult trace: Vec<[f32; 2]> is a count, then the pairs back to back.
    let result = EvalResult {
        eval: 0,
        job: 0,
        episode: 0,
        worker: WorkerId::new("w").unwrap(),
        checkpoint: blob_id(),
        scene: String::new(),
        world_seed: 0,
        task: String::new(),
        seed: 0,
        prior: WirePrior::Cvae,
        k: 0,
        success: false,
        termination: String::new(),
        collisions: 0,
        path_length_m: 0.5,
        final_goal_distance_m: 0.0,
        time_s: 0.0,
        steps: 0,
        inference_ms: 0.0,
        trace: vec![[1.0, 2.0], [3.0, 4.0]],
        error: None,
        oracle: EvalOracle::TrueLocalisation,
        outcome: OutcomeClass::Collision,
        localization: LocalizationStats {
            ticks: 300,
            mean_abs_nodes: 0.25,
            max_abs_nodes: 3,
            off_fraction: 0.5,
            late_off_fraction: 1.0,
        },
    };
    let b = body(&result);
    let mut tail = vec![2u8];
    for v in [1.0f32, 2.0, 3.0, 4.0] {
        tail.extend_from_slice(&v.to_le_bytes());
    }
    tail.push(0); // error: None
    tail.push(1); // oracle: EvalOracle::TrueLocalisation is variant 1
    tail.push(3); // outcome: OutcomeClass::Collision is variant 3
    tail.extend_from_slice(&[0xfb, 0x2c, 0x01]); // localization.ticks 300: varint marker 251 + u16
    tail.extend_from_slice(&0.25f32.to_le_bytes());
    tail.push(3); // max_abs_nodes
    tail.extend_from_slice(&0.5f32.to_le_bytes());
    tail.extend_from_slice(&1.0f32.to_le_bytes());
    assert_eq!(&b[b.len() - tail.len()..], &tail[..]);
    assert!(b.windows(4).any(|w| w == 0.5f32.to_le_bytes()), "path_length_m as 4 LE bytes");
    assert!(b.contains(&2), "WirePrior::Cvae is variant 2");
}

#[test]
fn the_chunk_hash_list_is_one_byte_string() {
    let mut m = example_manifest().content;
    let one = bincode::serde::encode_to_vec(&m, bincode::config::standard()).unwrap();
    m.chunk_size = 4;
    m.total_size = 32;
    m.chunk_sha256 = (0..8u8).map(|i| [i; 32]).collect();
    let eight = bincode::serde::encode_to_vec(&m, bincode::config::standard()).unwrap();
    // One hash: 0x20 then 32 bytes; eight hashes: 256 bytes, so the varint marker 251 + u16.
    let find = |bytes: &[u8], prefix: &[u8], hash0: &[u8]| {
        bytes.windows(prefix.len() + hash0.len()).any(|w| w[..prefix.len()] == *prefix && w[prefix.len()..] == *hash0)
    };
    let h: [u8; 32] = Sha256::digest(BLOB).into();
    assert!(find(&one, &[0x20], &h));
    assert!(find(&eight, &[0xfb, 0x00, 0x01], &[0; 32]));
    // A length that is not a multiple of 32 fails to decode.
    let manifest = example_manifest();
    let bytes = encode(&manifest).unwrap();
    let at = bytes.windows(33).position(|w| w[0] == 0x20 && w[1..] == h).unwrap();
    let mut bad = bytes.clone();
    bad[at] = 0x1f;
    bad.remove(at + 1);
    let n = (bad.len() - HEADER_LEN) as u32;
    bad[6..10].copy_from_slice(&n.to_le_bytes());
    assert!(matches!(decode::<CheckpointManifest>(&bad), Err(Error::Malformed { .. })));
}

#[test]
fn the_signing_bytes_are_the_domain_then_the_content_as_in_the_body() {
    let m = example_manifest();
    let bytes = encode(&m).unwrap();
    let body = &bytes[HEADER_LEN..];
    assert_eq!(MANIFEST_SIGNING_DOMAIN, b"navifleet/checkpoint-manifest/v1\0");
    assert_eq!(MANIFEST_SIGNING_DOMAIN.len(), 33);
    // The body is the content, then the signature as 0x40 + 64 bytes.
    let (content, sig) = body.split_at(body.len() - 65);
    assert_eq!(sig[0], 0x40);
    assert_eq!(&sig[1..], &m.signature);
    let mut signing = MANIFEST_SIGNING_DOMAIN.to_vec();
    signing.extend_from_slice(content);
    assert_eq!(m.signing_bytes().unwrap(), signing);
    // Plain RFC 8032 ed25519 over those bytes verifies (ed25519-dalek, strict), with the
    // public key the content names as its signer.
    let key = TrainerKey::from_seed(&[7; 32]);
    assert_eq!(m.content.signer, key.public().to_bytes());
    let vk = ed25519_dalek::VerifyingKey::from_bytes(&m.content.signer).unwrap();
    vk.verify_strict(&signing, &ed25519_dalek::Signature::from_bytes(&m.signature)).unwrap();
    let mut trusted = TrustedKeys::new();
    trusted.insert(key.public());
    trusted.verify(&m).unwrap();
    // Any changed content byte breaks it.
    let mut forged = m.clone();
    forged.content.step += 1;
    assert!(trusted.verify(&forged).is_err());
}
