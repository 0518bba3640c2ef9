//! `escape certs`: a CA, a certificate for the services and one for clients, and bearer
//! tokens, so that a cluster with TLS and tokens needs nothing else installed (no openssl,
//! no cfssl). docs/DISTRIBUTED.md, "Security".

use anyhow::{Context, Result, bail};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(clap::Args, Debug, Clone)]
pub struct CertsArgs {
    /// Folder to write into (made if missing): ca.pem, ca-key.pem, server.pem,
    /// server-key.pem, client.pem, client-key.pem (and token, actor-token with --token).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The names the services are reached by (DNS names or IP addresses, comma-separated):
    /// they go into server.pem, which every role serves (and shows as its client certificate).
    #[arg(long, value_delimiter = ',', default_value = "localhost,127.0.0.1")]
    pub hosts: Vec<String>,
    /// Days the certificates are valid for.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// Also write bearer tokens: `token` (a full-scope token, then the actors' token with
    /// scope `actor`: the servers' file) and `actor-token` (the actors' token alone: the
    /// actors', evaluator's and robots' file).
    #[arg(long)]
    pub token: bool,
    /// Replace files that exist (a rotation: restart every role afterwards).
    #[arg(long, conflicts_with = "if_missing")]
    pub force: bool,
    /// Do nothing if ca.pem exists already (a one-shot step that runs on every start).
    #[arg(long)]
    pub if_missing: bool,
}

/// What `escape certs` writes, in order.
pub const FILES: [&str; 6] =
    ["ca.pem", "ca-key.pem", "server.pem", "server-key.pem", "client.pem", "client-key.pem"];

fn params(names: Vec<String>, cn: &str, days: u32) -> Result<CertificateParams> {
    let mut p = CertificateParams::new(names).context("the host names")?;
    p.distinguished_name.push(DnType::CommonName, cn);
    p.distinguished_name.push(DnType::OrganizationName, "escape");
    let now = time::OffsetDateTime::now_utc();
    // An hour back, for clocks a little behind this one.
    p.not_before = now - time::Duration::hours(1);
    p.not_after = now + time::Duration::days(i64::from(days));
    Ok(p)
}

/// Writes `dir/name`, durably: keys and tokens for the owner only from the first byte.
fn write(dir: &Path, name: &str, text: &str, secret: bool) -> Result<()> {
    let path = dir.join(name);
    let write = if secret { escape_sim::files::write_secret } else { escape_sim::files::write_atomic };
    write(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// A token: 32 random bytes, hex (64 characters).
fn new_token() -> String {
    use rand::RngCore;
    let mut b = [0u8; 32];
    rand::rng().fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

pub fn run(args: &CertsArgs) -> Result<ExitCode> {
    if args.hosts.iter().all(|h| h.trim().is_empty()) {
        bail!("--hosts: give at least one name the services are reached by (e.g. replay,learner,localhost)");
    }
    if args.days == 0 {
        bail!("--days: must be at least 1");
    }
    let hosts: Vec<String> =
        args.hosts.iter().map(|h| h.trim().to_string()).filter(|h| !h.is_empty()).collect();
    let ca_path = args.out.join("ca.pem");
    if ca_path.exists() && args.if_missing {
        println!("{} exists: kept ({} and the rest as they are)", ca_path.display(), args.out.display());
        return Ok(ExitCode::SUCCESS);
    }
    let mut names: Vec<&str> = FILES.to_vec();
    if args.token {
        names.extend(["token", "actor-token"]);
    }
    if !args.force
        && let Some(f) = names.iter().find(|f| args.out.join(f).exists())
    {
        bail!(
            "{} exists: --force replaces every file (then restart every role), --if-missing keeps them",
            args.out.join(f).display()
        );
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("making {}", args.out.display()))?;

    let mut ca = params(Vec::new(), "escape CA", args.days)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca, &ca_key);

    let mut server = params(hosts.clone(), &hosts[0], args.days)?;
    server.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    server.extended_key_usages =
        vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    let server_key = KeyPair::generate()?;
    let server_cert = server.signed_by(&server_key, &issuer)?;

    let mut client = params(Vec::new(), "escape client", args.days)?;
    client.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    let client_key = KeyPair::generate()?;
    let client_cert = client.signed_by(&client_key, &issuer)?;

    write(&args.out, "ca.pem", &ca_cert.pem(), false)?;
    write(&args.out, "ca-key.pem", &ca_key.serialize_pem(), true)?;
    write(&args.out, "server.pem", &server_cert.pem(), false)?;
    write(&args.out, "server-key.pem", &server_key.serialize_pem(), true)?;
    write(&args.out, "client.pem", &client_cert.pem(), false)?;
    write(&args.out, "client-key.pem", &client_key.serialize_pem(), true)?;
    if args.token {
        let (full, actor) = (new_token(), new_token());
        write(
            &args.out,
            "token",
            &format!(
                "# escape certs: the servers' tokens (the first is sent by this file's clients)\n{full}\n{actor} actor\n"
            ),
            true,
        )?;
        write(&args.out, "actor-token", &format!("{actor} actor\n"), true)?;
    }
    println!(
        "wrote {} in {} (valid {} days; server.pem for {})",
        names.join(", "),
        args.out.display(),
        args.days,
        hosts.join(", ")
    );
    println!(
        "every role: --tls-cert {d}/server.pem --tls-key {d}/server-key.pem --tls-ca {d}/ca.pem \
         --tls-client-ca {d}/ca.pem{t}",
        d = args.out.display(),
        t = if args.token {
            format!(" --token-file {}/token (actors: actor-token)", args.out.display())
        } else {
            String::new()
        }
    );
    Ok(ExitCode::SUCCESS)
}
