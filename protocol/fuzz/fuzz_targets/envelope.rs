//! Coverage-guided fuzzing of the envelope decoder, for every kind.
//!
//! `decode_any` dispatches on the header's kind, so the fuzzer reaches every kind's body decoder
//! by finding its code; each input is additionally decoded as every kind directly, so bodies are
//! also tried against decoders of the wrong kind. Anything accepted must re-encode stably.

#![no_main]

use libfuzzer_sys::fuzz_target;
use navifleet_protocol::{AnyMessage, HEADER_LEN, Kind, decode_any};

fuzz_target!(|data: &[u8]| {
    if let Ok(msg) = decode_any(data) {
        check_stable(&msg);
    }
    if data.len() >= HEADER_LEN {
        let mut relabelled = data.to_vec();
        for kind in Kind::ALL {
            relabelled[4..6].copy_from_slice(&(*kind as u16).to_le_bytes());
            if let Ok(msg) = decode_any(&relabelled) {
                check_stable(&msg);
            }
        }
    }
});

fn check_stable(msg: &AnyMessage) {
    let bytes = msg.encode().expect("an accepted message re-encodes");
    let again = decode_any(&bytes).expect("a re-encoded message decodes");
    assert_eq!(again.encode().expect("re-encodes"), bytes);
}
