//! The certificates of a cluster with TLS (`escape certs`): a CA, a certificate for the
//! services (every role serves it, and shows it as its client certificate) and one for
//! clients, signed by the CA, so that TLS needs nothing else installed (no openssl, no
//! cfssl). docs/DISTRIBUTED.md, "Security".

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// What [`issue`] makes, in this order: (file name, PEM text, whether it is a secret).
pub const FILES: [&str; 6] =
    ["ca.pem", "ca-key.pem", "server.pem", "server-key.pem", "client.pem", "client-key.pem"];

/// Why certificates could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CertsError {
    #[error("--hosts: give at least one name the services are reached by (e.g. replay,learner,localhost)")]
    NoHosts,
    #[error("--days: must be at least 1")]
    NoDays,
    #[error("the host names: {0}")]
    Hosts(rcgen::Error),
    #[error("making the certificates: {0}")]
    Rcgen(#[from] rcgen::Error),
    #[error("no random bytes for a token")]
    Random,
}

/// One file [`issue`] made.
pub struct Pem {
    pub name: &'static str,
    pub text: String,
    /// A private key: to be readable by its owner only.
    pub secret: bool,
}

fn params(names: Vec<String>, cn: &str, days: u32) -> Result<CertificateParams, CertsError> {
    let mut p = CertificateParams::new(names).map_err(CertsError::Hosts)?;
    p.distinguished_name.push(DnType::CommonName, cn);
    p.distinguished_name.push(DnType::OrganizationName, "escape");
    let now = time::OffsetDateTime::now_utc();
    // An hour back, for clocks a little behind this one.
    p.not_before = now - time::Duration::hours(1);
    p.not_after = now + time::Duration::days(i64::from(days));
    Ok(p)
}

/// Whether [`issue`] would take `hosts` and `days` (checked before any file is looked at, so
/// that a bad option is named whatever the folder holds).
pub fn check(hosts: &[String], days: u32) -> Result<(), CertsError> {
    if hosts.is_empty() {
        return Err(CertsError::NoHosts);
    }
    if days == 0 {
        return Err(CertsError::NoDays);
    }
    Ok(())
}

/// A CA, a server certificate for `hosts` (the first is its common name) and a client
/// certificate, valid `days` days from an hour ago, in the order of [`FILES`].
pub fn issue(hosts: &[String], days: u32) -> Result<Vec<Pem>, CertsError> {
    check(hosts, days)?;
    let mut ca = params(Vec::new(), "escape CA", days)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca, &ca_key);

    let mut server = params(hosts.to_vec(), &hosts[0], days)?;
    server.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    server.extended_key_usages =
        vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    let server_key = KeyPair::generate()?;
    let server_cert = server.signed_by(&server_key, &issuer)?;

    let mut client = params(Vec::new(), "escape client", days)?;
    client.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    let client_key = KeyPair::generate()?;
    let client_cert = client.signed_by(&client_key, &issuer)?;

    let texts = [
        ca_cert.pem(),
        ca_key.serialize_pem(),
        server_cert.pem(),
        server_key.serialize_pem(),
        client_cert.pem(),
        client_key.serialize_pem(),
    ];
    Ok(FILES
        .iter()
        .zip(texts)
        .map(|(name, text)| Pem { name, text, secret: name.ends_with("-key.pem") })
        .collect())
}

/// Two bearer tokens (32 random bytes each, hex): the servers' file (a full-scope token, the
/// one its clients send, then the actors' token with scope `actor`) and the actors' file
/// (the actors' token alone: for the actors, the evaluator and robots).
pub fn tokens() -> Result<(String, String), CertsError> {
    use ring::rand::SecureRandom;
    let token = || {
        let mut b = [0u8; 32];
        ring::rand::SystemRandom::new().fill(&mut b).map_err(|_| CertsError::Random)?;
        Ok::<_, CertsError>(b.iter().map(|x| format!("{x:02x}")).collect::<String>())
    };
    let (full, actor) = (token()?, token()?);
    let servers = format!(
        "# escape certs: the servers' tokens (the first is sent by this file's clients)\n{full}\n{actor} actor\n"
    );
    Ok((servers, format!("{actor} actor\n")))
}
