//! The deployment's PKI: one CA and, per node of the inventory, an ECDSA P-256 key and a
//! certificate signed by the CA whose common name is the node id (the name the site routers'
//! access control knows it by).
//!
//! # Layout
//!
//! ```text
//! pki/ca.crt                 the CA certificate (every node trusts it)
//! pki/ca.key                 the CA key (0600; keep it off the nodes)
//! pki/nodes/<id>/cert.pem    the node's certificate
//! pki/nodes/<id>/key.pem     the node's key (0600)
//! ```
//!
//! # Idempotence
//!
//! [`ensure`] creates the CA once and never overwrites an existing CA key: a CA key without its
//! certificate (or the reverse), or a pair that does not match, is an error to resolve by hand,
//! because replacing the CA silently would cut every deployed node off. A node's existing
//! certificate is kept when it is still right: it verifies against the CA for the usages of the
//! node's role (webpki, the verifier rustls uses), its common name is the id, its SANs are exactly
//! the inventory's hosts (plus the id), its key file holds the matching key, and it does not
//! expire within [`PkiOptions::renew_within_days`]. Otherwise it is reissued, with a new key, and
//! the report says why. `--renew <id>` reissues one on purpose (a suspected key leak).
//!
//! # Revocation
//!
//! Zenoh 1.10's TLS links take no revocation list, so a certificate stays valid until it expires.
//! `--renew` gives a node a new key but does not invalidate the old certificate, which carries
//! the same common name and so the same access rules. What does cut a node off: removing it
//! from the inventory and regenerating the site routers' configs (its certificate still
//! completes the handshake, but its name has no rules left and everything is denied), or giving
//! it a new id; replacing the CA cuts off everyone. Hence the short default validity.
//!
//! # Certificates
//!
//! * CA: `CN=navifleet <deployment> CA`, CA with path length 0 (it signs node certificates only).
//! * Nodes: `CN=<id>`, `OU=<role>`, SANs = hosts + the id (when the id is a DNS label), key usage
//!   digital signature, extended key usage client auth, and for routers also server auth. So a
//!   worker's or robot's stolen key cannot impersonate a router: rustls refuses a server
//!   certificate without server auth, whatever its SANs say.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose, PKCS_ECDSA_P256_SHA256,
};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, UnixTime};
use time::{Duration, OffsetDateTime};
use x509_parser::prelude::{FromDer, GeneralName, X509Certificate};

use crate::error::{OpsError, Result};
use crate::fsutil::{PUBLIC_MODE, SECRET_MODE, create_dir, mode_of, read_text, write_atomic};
use crate::inventory::{Inventory, Node, Role};

/// Largest certificate or key file read.
pub const MAX_PEM_BYTES: u64 = 64 << 10;
/// Default validity of the CA, days.
pub const DEFAULT_CA_DAYS: u32 = 3650;
/// Default validity of a node certificate, days.
pub const DEFAULT_NODE_DAYS: u32 = 397;
/// Default: reissue a node certificate that expires within this many days.
pub const DEFAULT_RENEW_WITHIN_DAYS: u32 = 30;

/// Where the files of a PKI folder are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PkiPaths {
    root: PathBuf,
}

impl PkiPaths {
    /// The PKI folder `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `ca.crt`.
    pub fn ca_cert(&self) -> PathBuf {
        self.root.join("ca.crt")
    }
    /// `ca.key`.
    pub fn ca_key(&self) -> PathBuf {
        self.root.join("ca.key")
    }
    /// `nodes/<id>/`.
    pub fn node_dir(&self, id: &str) -> PathBuf {
        self.root.join("nodes").join(id)
    }
    /// `nodes/<id>/cert.pem`.
    pub fn node_cert(&self, id: &str) -> PathBuf {
        self.node_dir(id).join("cert.pem")
    }
    /// `nodes/<id>/key.pem`.
    pub fn node_key(&self, id: &str) -> PathBuf {
        self.node_dir(id).join("key.pem")
    }
}

/// How [`ensure`] issues certificates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PkiOptions {
    /// Node ids to reissue even if their certificate is still right.
    pub renew: Vec<String>,
    /// Validity of a new CA, days. Default [`DEFAULT_CA_DAYS`].
    pub ca_days: u32,
    /// Validity of a new node certificate, days. Default [`DEFAULT_NODE_DAYS`].
    pub node_days: u32,
    /// Reissue a certificate expiring within this many days. Default [`DEFAULT_RENEW_WITHIN_DAYS`].
    pub renew_within_days: u32,
}

impl Default for PkiOptions {
    fn default() -> Self {
        Self {
            renew: vec![],
            ca_days: DEFAULT_CA_DAYS,
            node_days: DEFAULT_NODE_DAYS,
            renew_within_days: DEFAULT_RENEW_WITHIN_DAYS,
        }
    }
}

impl PkiOptions {
    /// Checks the numbers; the error names the bad option.
    pub fn validate(&self) -> Result<()> {
        if !(1..=36_500).contains(&self.ca_days) {
            return Err(OpsError::field("--ca-days", "must be 1..=36500"));
        }
        if !(1..=36_500).contains(&self.node_days) {
            return Err(OpsError::field("--node-days", "must be 1..=36500"));
        }
        if self.renew_within_days >= self.node_days {
            return Err(OpsError::field("--renew-within-days", "must be less than --node-days"));
        }
        Ok(())
    }
}

/// What happened to one node in [`ensure`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeOutcome {
    /// Its certificate was still right and was kept.
    Kept,
    /// A new key and certificate were issued, for this reason.
    Issued(String),
}

/// What [`ensure`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PkiReport {
    /// Whether the CA was created by this run.
    pub ca_created: bool,
    /// Per node id, in inventory order.
    pub nodes: Vec<(String, NodeOutcome)>,
}

impl std::fmt::Display for PkiReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "CA: {}", if self.ca_created { "created" } else { "kept" })?;
        for (id, outcome) in &self.nodes {
            match outcome {
                NodeOutcome::Kept => writeln!(f, "{id}: kept")?,
                NodeOutcome::Issued(why) => writeln!(f, "{id}: issued ({why})")?,
            }
        }
        Ok(())
    }
}

/// The CA in memory: its certificate and key.
struct Ca {
    cert_der: CertificateDer<'static>,
    issuer: Issuer<'static, KeyPair>,
}

/// Creates or completes the PKI under `out` for every node of `inventory` (see the module docs).
/// `now` is the issuing time (a parameter so tests can move the clock).
pub fn ensure(inventory: &Inventory, out: &Path, options: &PkiOptions, now: OffsetDateTime) -> Result<PkiReport> {
    options.validate()?;
    for id in &options.renew {
        if inventory.node(id).is_none() {
            return Err(OpsError::UnknownNode { id: id.clone() });
        }
    }
    let paths = PkiPaths::new(out);
    create_dir(out, 0o700)?;
    let (ca, ca_created) = load_or_create_ca(&paths, &inventory.deployment, options, now)?;
    let mut nodes = Vec::new();
    for node in inventory.nodes() {
        let reason = if options.renew.contains(&node.id) {
            Some("--renew".to_owned())
        } else {
            check_node(&paths, &ca, &node, options, now)?
        };
        let outcome = match reason {
            None => NodeOutcome::Kept,
            Some(reason) => {
                issue_node(&paths, &ca, &node, options, now)?;
                tracing::info!(node = %node.id, role = node.role.name(), %reason, "issued a certificate");
                NodeOutcome::Issued(reason)
            }
        };
        nodes.push((node.id.clone(), outcome));
    }
    Ok(PkiReport { ca_created, nodes })
}

fn load_or_create_ca(
    paths: &PkiPaths,
    deployment: &str,
    options: &PkiOptions,
    now: OffsetDateTime,
) -> Result<(Ca, bool)> {
    let (cert_path, key_path) = (paths.ca_cert(), paths.ca_key());
    match (cert_path.exists(), key_path.exists()) {
        (false, false) => {
            let key = KeyPair::generate_for(&PKCS_ECDSA_P256_SHA256)
                .map_err(|e| OpsError::crypto("generate the CA key", e))?;
            let mut params = CertificateParams::default();
            let mut dn = DistinguishedName::new();
            dn.push(DnType::CommonName, format!("navifleet {deployment} CA"));
            dn.push(DnType::OrganizationName, "navifleet");
            params.distinguished_name = dn;
            params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
            params.key_usages =
                vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
            params.not_before = now - Duration::hours(1);
            params.not_after = now + Duration::days(i64::from(options.ca_days));
            let cert = params.self_signed(&key).map_err(|e| OpsError::crypto("self-sign the CA", e))?;
            // Key first: a crash between the two writes leaves a key without a certificate,
            // which the next run refuses loudly instead of minting a second CA.
            write_atomic(&key_path, key.serialize_pem().as_bytes(), SECRET_MODE)?;
            write_atomic(&cert_path, cert.pem().as_bytes(), PUBLIC_MODE)?;
            tracing::info!(path = %cert_path.display(), "created the CA");
            Ok((Ca { cert_der: cert.der().clone(), issuer: Issuer::new(params, key) }, true))
        }
        (true, true) => {
            let cert_pem = read_text(&cert_path, MAX_PEM_BYTES, "a certificate")?;
            let key_pem = read_text(&key_path, MAX_PEM_BYTES, "a private key")?;
            let key = KeyPair::from_pem(&key_pem)
                .map_err(|e| OpsError::pki(&key_path, format!("is not a PEM private key: {e}")))?;
            let cert_der = CertificateDer::from_pem_slice(cert_pem.as_bytes())
                .map_err(|e| OpsError::pki(&cert_path, format!("is not a PEM certificate: {e}")))?;
            let (_, cert) = X509Certificate::from_der(cert_der.as_ref())
                .map_err(|e| OpsError::pki(&cert_path, format!("does not parse: {e}")))?;
            if cert.public_key().subject_public_key.data.as_ref() != key.public_key_raw() {
                return Err(OpsError::pki(&key_path, "does not match ca.crt: restore the matching pair"));
            }
            if !cert.is_ca() {
                return Err(OpsError::pki(&cert_path, "is not a CA certificate"));
            }
            let not_after = cert.validity().not_after.to_datetime();
            if not_after <= now {
                return Err(OpsError::pki(
                    &cert_path,
                    format!(
                        "the CA expired on {not_after}; replacing a CA is manual: move ca.crt and ca.key away, rerun, redeploy every node"
                    ),
                ));
            }
            tighten_key_mode(&key_path)?;
            let issuer = Issuer::from_ca_cert_der(&cert_der, key)
                .map_err(|e| OpsError::pki(&cert_path, format!("cannot sign with this CA: {e}")))?;
            Ok((Ca { cert_der: cert_der.into_owned(), issuer }, false))
        }
        (false, true) => Err(OpsError::pki(
            &key_path,
            "exists without ca.crt: restore ca.crt (this tool never replaces an existing CA key)",
        )),
        (true, false) => Err(OpsError::pki(
            &cert_path,
            "exists without ca.key: restore ca.key, or move ca.crt away to start a new CA",
        )),
    }
}

/// A key file readable by others is fixed to 0600 (and said so), not silently left open.
fn tighten_key_mode(path: &Path) -> Result<()> {
    let mode = mode_of(path)?;
    if mode & 0o077 != 0 {
        tracing::warn!(path = %path.display(), mode = format!("{mode:o}"), "private key was readable by others; set to 0600");
        std::fs::set_permissions(path, std::os::unix::fs::PermissionsExt::from_mode(SECRET_MODE))
            .map_err(|e| OpsError::io("chmod", path, e))?;
    }
    Ok(())
}

/// The SANs a node's certificate must carry: its hosts, then its id when the id is a DNS label
/// (ids may contain `_`, which is not valid in a DNS name).
pub fn expected_sans(node: &Node) -> Vec<String> {
    let mut sans: Vec<String> = node.hosts.clone();
    if crate::inventory::valid_host(&node.id) && !sans.iter().any(|h| h.eq_ignore_ascii_case(&node.id)) {
        sans.push(node.id.clone());
    }
    sans
}

/// The extended key usages of `role`'s certificates.
fn usages(role: Role) -> Vec<ExtendedKeyUsagePurpose> {
    match role {
        Role::Router => vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth],
        _ => vec![ExtendedKeyUsagePurpose::ClientAuth],
    }
}

fn issue_node(paths: &PkiPaths, ca: &Ca, node: &Node, options: &PkiOptions, now: OffsetDateTime) -> Result<()> {
    let op = |what: &str| format!("{what} of {}", node.id);
    let key =
        KeyPair::generate_for(&PKCS_ECDSA_P256_SHA256).map_err(|e| OpsError::crypto(op("generate the key"), e))?;
    let mut params = CertificateParams::new(expected_sans(node)).map_err(|e| OpsError::crypto(op("the SANs"), e))?;
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, node.id.as_str());
    dn.push(DnType::OrganizationName, "navifleet");
    dn.push(DnType::OrganizationalUnitName, node.role.name());
    params.distinguished_name = dn;
    params.is_ca = IsCa::ExplicitNoCa;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = usages(node.role);
    params.use_authority_key_identifier_extension = true;
    params.not_before = now - Duration::hours(1);
    params.not_after = now + Duration::days(i64::from(options.node_days));
    let cert = params.signed_by(&key, &ca.issuer).map_err(|e| OpsError::crypto(op("sign the certificate"), e))?;
    create_dir(&paths.node_dir(&node.id), 0o755)?;
    // Key first: after a crash between the writes the old certificate no longer matches the new
    // key, and the next run reissues.
    write_atomic(&paths.node_key(&node.id), key.serialize_pem().as_bytes(), SECRET_MODE)?;
    write_atomic(&paths.node_cert(&node.id), cert.pem().as_bytes(), PUBLIC_MODE)?;
    Ok(())
}

/// `None` if the node's certificate is still right, else why it must be reissued. Errors only
/// for local failures (a folder that cannot be read).
fn check_node(
    paths: &PkiPaths,
    ca: &Ca,
    node: &Node,
    options: &PkiOptions,
    now: OffsetDateTime,
) -> Result<Option<String>> {
    let (cert_path, key_path) = (paths.node_cert(&node.id), paths.node_key(&node.id));
    if !cert_path.exists() || !key_path.exists() {
        return Ok(Some("new".into()));
    }
    let cert_pem = match read_text(&cert_path, MAX_PEM_BYTES, "a certificate") {
        Ok(t) => t,
        Err(e) => return Ok(Some(format!("unreadable certificate: {e}"))),
    };
    let key_pem = match read_text(&key_path, MAX_PEM_BYTES, "a private key") {
        Ok(t) => t,
        Err(e) => return Ok(Some(format!("unreadable key: {e}"))),
    };
    let Ok(cert_der) = CertificateDer::from_pem_slice(cert_pem.as_bytes()) else {
        return Ok(Some("cert.pem is not a PEM certificate".into()));
    };
    if let Err(reason) = verify_node_cert(&ca.cert_der, &cert_der, node, now) {
        return Ok(Some(reason));
    }
    let Ok((_, cert)) = X509Certificate::from_der(cert_der.as_ref()) else {
        return Ok(Some("cert.pem does not parse".into()));
    };
    let not_after = cert.validity().not_after.to_datetime();
    if not_after - now < Duration::days(i64::from(options.renew_within_days)) {
        return Ok(Some(format!("expires on {not_after}")));
    }
    let Ok(key) = KeyPair::from_pem(&key_pem) else {
        return Ok(Some("key.pem is not a PEM private key".into()));
    };
    if cert.public_key().subject_public_key.data.as_ref() != key.public_key_raw() {
        return Ok(Some("key.pem does not match cert.pem".into()));
    }
    tighten_key_mode(&key_path)?;
    Ok(None)
}

fn unix_time(t: OffsetDateTime) -> UnixTime {
    UnixTime::since_unix_epoch(std::time::Duration::from_secs(t.unix_timestamp().max(0) as u64))
}

/// Checks `cert` the way a peer will: it chains to `ca` at `now` for every usage of the node's
/// role (webpki), its common name is the node id and its SANs are exactly [`expected_sans`].
/// The error says what is wrong. Public so that tests and operators can check a deployed file.
pub fn verify_node_cert(
    ca: &CertificateDer<'_>,
    cert: &CertificateDer<'_>,
    node: &Node,
    now: OffsetDateTime,
) -> std::result::Result<(), String> {
    let anchor = webpki::anchor_from_trusted_cert(ca).map_err(|e| format!("the CA is not a trust anchor: {e}"))?;
    let ee = webpki::EndEntityCert::try_from(cert).map_err(|e| format!("not an end-entity certificate: {e}"))?;
    let algs = [webpki::ring::ECDSA_P256_SHA256, webpki::ring::ECDSA_P384_SHA384];
    let mut checks = vec![("client auth", webpki::KeyUsage::client_auth())];
    if node.role == Role::Router {
        checks.push(("server auth", webpki::KeyUsage::server_auth()));
    }
    for (name, usage) in checks {
        ee.verify_for_usage(&algs, std::slice::from_ref(&anchor), &[], unix_time(now), usage, None, None)
            .map_err(|e| format!("does not verify against the CA for {name}: {e}"))?;
    }
    let (_, parsed) = X509Certificate::from_der(cert.as_ref()).map_err(|e| format!("does not parse: {e}"))?;
    let cn = parsed.subject().iter_common_name().next().and_then(|c| c.as_str().ok()).unwrap_or_default();
    if cn != node.id {
        return Err(format!("common name is {cn:?}, not {:?}", node.id));
    }
    let mut have: Vec<String> = match parsed.subject_alternative_name() {
        Ok(Some(ext)) => ext
            .value
            .general_names
            .iter()
            .filter_map(|n| match n {
                GeneralName::DNSName(d) => Some(d.to_ascii_lowercase()),
                GeneralName::IPAddress(b) => ip_from_bytes(b).map(|ip| ip.to_string()),
                _ => None,
            })
            .collect(),
        Ok(None) => vec![],
        Err(e) => return Err(format!("bad subjectAltName: {e}")),
    };
    let mut want: Vec<String> = expected_sans(node)
        .iter()
        .map(|s| match s.parse::<std::net::IpAddr>() {
            Ok(ip) => ip.to_string(),
            Err(_) => s.to_ascii_lowercase(),
        })
        .collect();
    have.sort();
    want.sort();
    if have != want {
        return Err(format!("SANs are {have:?}, the inventory wants {want:?}"));
    }
    Ok(())
}

fn ip_from_bytes(b: &[u8]) -> Option<std::net::IpAddr> {
    match b.len() {
        4 => <[u8; 4]>::try_from(b).ok().map(std::net::IpAddr::from),
        16 => <[u8; 16]>::try_from(b).ok().map(std::net::IpAddr::from),
        _ => None,
    }
}

/// Reads a PEM certificate file into DER (for [`verify_node_cert`]).
pub fn read_cert(path: &Path) -> Result<CertificateDer<'static>> {
    let pem = read_text(path, MAX_PEM_BYTES, "a certificate")?;
    CertificateDer::from_pem_slice(pem.as_bytes())
        .map_err(|e| OpsError::pki(path, format!("is not a PEM certificate: {e}")))
}
