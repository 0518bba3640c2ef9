//! `escape certs`: the cluster's certificates (made by `escape_proto::certs`) and bearer
//! tokens, written where the roles read them. docs/DISTRIBUTED.md, "Security".

use anyhow::{Context, Result, bail};
use escape_proto::certs::{FILES, issue};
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

/// Writes `dir/name`, durably: keys and tokens for the owner only from the first byte.
fn write(dir: &Path, name: &str, text: &str, secret: bool) -> Result<()> {
    let path = dir.join(name);
    let write = if secret { escape_sim::files::write_secret } else { escape_sim::files::write_atomic };
    write(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

pub fn run(args: &CertsArgs) -> Result<ExitCode> {
    let hosts: Vec<String> =
        args.hosts.iter().map(|h| h.trim().to_string()).filter(|h| !h.is_empty()).collect();
    escape_proto::certs::check(&hosts, args.days)?;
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
    let pems = issue(&hosts, args.days)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("making {}", args.out.display()))?;
    for p in &pems {
        write(&args.out, p.name, &p.text, p.secret)?;
    }
    if args.token {
        let (servers, actors) = escape_proto::certs::tokens()?;
        write(&args.out, "token", &servers, true)?;
        write(&args.out, "actor-token", &actors, true)?;
    }
    let (d, days, hosts) = (args.out.display(), args.days, hosts.join(", "));
    println!("wrote {} in {d} (valid {days} days; server.pem for {hosts})", names.join(", "));
    let t = if args.token { format!(" --token-file {d}/token (actors: actor-token)") } else { String::new() };
    println!(
        "every role: --tls-cert {d}/server.pem --tls-key {d}/server-key.pem --tls-ca {d}/ca.pem \
         --tls-client-ca {d}/ca.pem{t}"
    );
    Ok(ExitCode::SUCCESS)
}
