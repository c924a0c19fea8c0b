//! The PKI: created once, idempotent, `--renew`, keys 0600, and certificates that a TLS peer
//! (webpki, the verifier rustls and so zenoh use) accepts for the right name and usage.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use navifleet_ops::inventory::{Inventory, Node, Role};
use navifleet_ops::pki::{self, NodeOutcome, PkiOptions, PkiPaths, read_cert, verify_node_cert};
use navifleet_ops::{OpsError, fsutil};
use rustls_pki_types::{CertificateDer, ServerName, UnixTime};
use time::{Duration, OffsetDateTime};
use x509_parser::prelude::{FromDer, X509Certificate};

const INVENTORY: &str = r#"
deployment = "lab"
[[routers]]
id = "site"
hosts = ["localhost", "127.0.0.1"]
listen = ["tls/127.0.0.1:7447"]
[[trainers]]
id = "trainer"
[[workers]]
id = "w1"
[[robots]]
id = "r1"
groups = ["lab"]
[[robots]]
id = "r_2"
groups = ["lab"]
[[operators]]
id = "ops1"
"#;

fn inventory(text: &str) -> Inventory {
    Inventory::parse(text, Path::new("inventory.toml")).unwrap()
}

fn now() -> OffsetDateTime {
    OffsetDateTime::now_utc()
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap()
}

fn unix(t: OffsetDateTime) -> UnixTime {
    UnixTime::since_unix_epoch(std::time::Duration::from_secs(t.unix_timestamp() as u64))
}

fn node(inv: &Inventory, id: &str) -> Node {
    inv.node(id).unwrap()
}

#[test]
fn first_run_creates_everything_with_private_keys_0600() {
    let dir = tempfile::tempdir().unwrap();
    let inv = inventory(INVENTORY);
    let report = pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(report.ca_created);
    assert_eq!(report.nodes.len(), 6);
    assert!(report.nodes.iter().all(|(_, o)| matches!(o, NodeOutcome::Issued(r) if r == "new")), "{report}");
    let paths = PkiPaths::new(dir.path());
    assert_eq!(fsutil::mode_of(&paths.ca_key()).unwrap(), 0o600);
    assert_eq!(fsutil::mode_of(&paths.ca_cert()).unwrap(), 0o644);
    for n in inv.nodes() {
        assert_eq!(fsutil::mode_of(&paths.node_key(&n.id)).unwrap(), 0o600, "{}", n.id);
        assert_eq!(fsutil::mode_of(&paths.node_cert(&n.id)).unwrap(), 0o644, "{}", n.id);
    }
    // Nothing but the layout: no temporaries left behind.
    let mut top: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    top.sort();
    assert_eq!(top, ["ca.crt", "ca.key", "nodes"]);
}

#[test]
fn certificates_have_the_id_as_cn_and_verify_against_the_ca() {
    let dir = tempfile::tempdir().unwrap();
    let inv = inventory(INVENTORY);
    pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    let paths = PkiPaths::new(dir.path());
    let ca = read_cert(&paths.ca_cert()).unwrap();
    let anchors = [webpki::anchor_from_trusted_cert(&ca).unwrap()];
    let algs = [webpki::ring::ECDSA_P256_SHA256];
    for n in inv.nodes() {
        let der = read_cert(&paths.node_cert(&n.id)).unwrap();
        let (_, parsed) = X509Certificate::from_der(der.as_ref()).unwrap();
        let cn = parsed.subject().iter_common_name().next().unwrap().as_str().unwrap().to_owned();
        assert_eq!(cn, n.id, "CN is the node id");
        // The issuer is the CA and the chain verifies for client auth, the usage of every node.
        let ee = webpki::EndEntityCert::try_from(&der).unwrap();
        ee.verify_for_usage(&algs, &anchors, &[], unix(now()), webpki::KeyUsage::client_auth(), None, None)
            .unwrap_or_else(|e| panic!("{}: {e}", n.id));
        let server =
            ee.verify_for_usage(&algs, &anchors, &[], unix(now()), webpki::KeyUsage::server_auth(), None, None);
        assert_eq!(server.is_ok(), n.role == Role::Router, "{}: only routers may act as TLS servers", n.id);
        verify_node_cert(&ca, &der, &n, now()).unwrap();
    }
    // The router's certificate is valid for the names clients connect to, and no others.
    let router = read_cert(&paths.node_cert("site")).unwrap();
    let ee = webpki::EndEntityCert::try_from(&router).unwrap();
    for name in ["localhost", "127.0.0.1", "site"] {
        ee.verify_is_valid_for_subject_name(&ServerName::try_from(name).unwrap())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    assert!(ee.verify_is_valid_for_subject_name(&ServerName::try_from("elsewhere.example").unwrap()).is_err());
    // An id with `_` is not a DNS name: it is the CN but not a SAN.
    let r2 = read_cert(&paths.node_cert("r_2")).unwrap();
    let (_, parsed) = X509Certificate::from_der(r2.as_ref()).unwrap();
    assert!(parsed.subject_alternative_name().unwrap().is_none_or(|s| s.value.general_names.is_empty()));
    // Expired: verification at a time past the validity fails.
    let later = now() + Duration::days(i64::from(pki::DEFAULT_NODE_DAYS) + 1);
    assert!(verify_node_cert(&ca, &read_cert(&paths.node_cert("w1")).unwrap(), &node(&inv, "w1"), later).is_err());
}

#[test]
fn a_certificate_of_another_ca_does_not_verify() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let inv = inventory(INVENTORY);
    pki::ensure(&inv, a.path(), &PkiOptions::default(), now()).unwrap();
    pki::ensure(&inv, b.path(), &PkiOptions::default(), now()).unwrap();
    let ca_a = read_cert(&PkiPaths::new(a.path()).ca_cert()).unwrap();
    let w1_b = read_cert(&PkiPaths::new(b.path()).node_cert("w1")).unwrap();
    let err = verify_node_cert(&ca_a, &w1_b, &node(&inv, "w1"), now()).unwrap_err();
    assert!(err.contains("does not verify"), "{err}");
}

#[test]
fn reruns_keep_the_ca_and_valid_certificates_and_renew_reissues_one() {
    let dir = tempfile::tempdir().unwrap();
    let inv = inventory(INVENTORY);
    let paths = PkiPaths::new(dir.path());
    pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    let snapshot = |id: &str| (read(&paths.node_cert(id)), read(&paths.node_key(id)));
    let (ca_key, ca_cert) = (read(&paths.ca_key()), read(&paths.ca_cert()));
    let before: Vec<_> = inv.nodes().iter().map(|n| snapshot(&n.id)).collect();

    let again = pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(!again.ca_created);
    assert!(again.nodes.iter().all(|(_, o)| *o == NodeOutcome::Kept), "{again}");
    assert_eq!(read(&paths.ca_key()), ca_key, "the CA key is never overwritten");
    assert_eq!(read(&paths.ca_cert()), ca_cert);
    let after: Vec<_> = inv.nodes().iter().map(|n| snapshot(&n.id)).collect();
    assert_eq!(before, after, "valid certificates and keys are kept byte for byte");

    let renew = PkiOptions { renew: vec!["r1".into()], ..Default::default() };
    let report = pki::ensure(&inv, dir.path(), &renew, now()).unwrap();
    for (id, outcome) in &report.nodes {
        let want = if id == "r1" { NodeOutcome::Issued("--renew".into()) } else { NodeOutcome::Kept };
        assert_eq!(*outcome, want, "{id}");
    }
    let (cert, key) = snapshot("r1");
    let (old_cert, old_key) = &before[inv.nodes().iter().position(|n| n.id == "r1").unwrap()];
    assert_ne!(&cert, old_cert, "--renew changes the certificate");
    assert_ne!(&key, old_key, "... and the key");
    assert_eq!(fsutil::mode_of(&paths.node_key("r1")).unwrap(), 0o600);
    assert_eq!(read(&paths.ca_key()), ca_key);
    let ca = read_cert(&paths.ca_cert()).unwrap();
    verify_node_cert(&ca, &CertificateDer::from(cert_der(&cert)), &node(&inv, "r1"), now()).unwrap();

    assert!(matches!(
        pki::ensure(&inv, dir.path(), &PkiOptions { renew: vec!["nobody".into()], ..Default::default() }, now()),
        Err(OpsError::UnknownNode { .. })
    ));
}

fn cert_der(pem: &[u8]) -> Vec<u8> {
    use rustls_pki_types::pem::PemObject;
    CertificateDer::from_pem_slice(pem).unwrap().to_vec()
}

#[test]
fn wrong_or_stale_certificates_are_reissued_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let inv = inventory(INVENTORY);
    let paths = PkiPaths::new(dir.path());
    pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    let outcome = |report: &pki::PkiReport, id: &str| report.nodes.iter().find(|(n, _)| n == id).unwrap().1.clone();

    // The inventory gives w1 a host: its SANs no longer match.
    let moved = inventory(&INVENTORY.replace("id = \"w1\"", "id = \"w1\"\nhosts = [\"w1.lab.example\"]"));
    let report = pki::ensure(&moved, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(matches!(outcome(&report, "w1"), NodeOutcome::Issued(r) if r.contains("SANs")), "{report}");
    assert_eq!(outcome(&report, "r1"), NodeOutcome::Kept);

    // A key that does not match its certificate (e.g. a crash between the two writes).
    std::fs::copy(paths.node_key("r1"), paths.node_key("ops1")).unwrap();
    let report = pki::ensure(&moved, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(matches!(outcome(&report, "ops1"), NodeOutcome::Issued(r) if r.contains("does not match")), "{report}");

    // A certificate signed by another CA.
    let other = tempfile::tempdir().unwrap();
    pki::ensure(&moved, other.path(), &PkiOptions::default(), now()).unwrap();
    std::fs::copy(PkiPaths::new(other.path()).node_cert("trainer"), paths.node_cert("trainer")).unwrap();
    std::fs::copy(PkiPaths::new(other.path()).node_key("trainer"), paths.node_key("trainer")).unwrap();
    let report = pki::ensure(&moved, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(matches!(outcome(&report, "trainer"), NodeOutcome::Issued(r) if r.contains("does not verify")), "{report}");

    // Garbage in cert.pem, and a missing key.
    std::fs::write(paths.node_cert("r1"), "not a certificate").unwrap();
    std::fs::remove_file(paths.node_key("site")).unwrap();
    let report = pki::ensure(&moved, dir.path(), &PkiOptions::default(), now()).unwrap();
    assert!(matches!(outcome(&report, "r1"), NodeOutcome::Issued(_)), "{report}");
    assert_eq!(outcome(&report, "site"), NodeOutcome::Issued("new".into()));

    // Close to expiry: a run 380 days later reissues every node certificate, keeps the CA.
    let ca_key = read(&paths.ca_key());
    let later = now() + Duration::days(380);
    let report = pki::ensure(&moved, dir.path(), &PkiOptions::default(), later).unwrap();
    assert!(!report.ca_created);
    assert!(report.nodes.iter().all(|(_, o)| matches!(o, NodeOutcome::Issued(r) if r.contains("expires"))), "{report}");
    assert_eq!(read(&paths.ca_key()), ca_key);

    // A private key left readable by others is tightened back to 0600.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(paths.node_key("w1"), std::fs::Permissions::from_mode(0o644)).unwrap();
    pki::ensure(&moved, dir.path(), &PkiOptions::default(), later).unwrap();
    assert_eq!(fsutil::mode_of(&paths.node_key("w1")).unwrap(), 0o600);
}

#[test]
fn a_broken_ca_is_an_error_never_a_new_ca() {
    let dir = tempfile::tempdir().unwrap();
    let inv = inventory(INVENTORY);
    let paths = PkiPaths::new(dir.path());
    pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap();
    let ca_key = read(&paths.ca_key());

    // The CA certificate lost: the key is not replaced.
    let cert = read(&paths.ca_cert());
    std::fs::remove_file(paths.ca_cert()).unwrap();
    let err = pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap_err();
    assert!(matches!(&err, OpsError::Pki { reason, .. } if reason.contains("without ca.crt")), "{err}");
    assert_eq!(read(&paths.ca_key()), ca_key);
    std::fs::write(paths.ca_cert(), &cert).unwrap();

    // The CA key lost.
    std::fs::remove_file(paths.ca_key()).unwrap();
    assert!(matches!(pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()), Err(OpsError::Pki { .. })));

    // A key of another CA next to this certificate.
    let other = tempfile::tempdir().unwrap();
    pki::ensure(&inv, other.path(), &PkiOptions::default(), now()).unwrap();
    std::fs::copy(PkiPaths::new(other.path()).ca_key(), paths.ca_key()).unwrap();
    let err = pki::ensure(&inv, dir.path(), &PkiOptions::default(), now()).unwrap_err();
    assert!(matches!(&err, OpsError::Pki { reason, .. } if reason.contains("does not match")), "{err}");

    // Bad options are refused before anything is written.
    let bad = PkiOptions { node_days: 10, renew_within_days: 30, ..Default::default() };
    assert!(matches!(pki::ensure(&inv, other.path(), &bad, now()), Err(OpsError::Inventory { .. })));
}
