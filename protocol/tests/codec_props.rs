//! Property tests of the envelope codec: every kind round-trips, arbitrary bytes never panic,
//! every truncation of a valid message is `Truncated`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic on failure

mod common;

use navifleet_protocol::*;
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn every_message_round_trips(msg in common::any_message()) {
        let bytes = msg.encode().unwrap();
        prop_assert_eq!(peek_kind(&bytes).unwrap(), msg.kind());
        prop_assert_eq!(peek_header(&bytes).unwrap().total_len(), bytes.len());
        prop_assert_eq!(decode_any(&bytes).unwrap(), msg);
    }

    #[test]
    fn every_truncation_is_truncated(msg in common::any_message(), cut in any::<prop::sample::Index>()) {
        let bytes = msg.encode().unwrap();
        let cut = cut.index(bytes.len());
        match decode_any(&bytes[..cut]) {
            Err(Error::Truncated { need, have }) => {
                prop_assert_eq!(have, cut);
                prop_assert!(need > have && need <= bytes.len());
            }
            other => prop_assert!(false, "cut at {cut}/{}: {other:?}", bytes.len()),
        }
    }

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode_any(&bytes);
    }

    #[test]
    fn random_bodies_behind_valid_headers_never_panic(
        kind in prop::sample::select(Kind::ALL.to_vec()),
        body in prop::collection::vec(any::<u8>(), 0..512),
    ) {
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        bytes.extend_from_slice(&(kind as u16).to_le_bytes());
        bytes.extend_from_slice(&(body.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&body);
        if let Err(e) = decode_any(&bytes) {
            prop_assert!(
                matches!(e, Error::Malformed { .. } | Error::Invalid { .. } | Error::InvalidId { .. }),
                "{e:?}"
            );
        }
    }

    #[test]
    fn flipped_bytes_never_panic(msg in common::any_message(), at in any::<prop::sample::Index>(), bit in 0u8..8) {
        let mut bytes = msg.encode().unwrap();
        let at = at.index(bytes.len());
        bytes[at] ^= 1 << bit;
        let _ = decode_any(&bytes);
    }
}
