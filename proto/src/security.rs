//! Who may talk to an escape service: bearer tokens with scopes, and TLS (server
//! certificates, and mutual TLS with client certificates). Both are set once per process,
//! before any server or client starts, from the global `--token-file` and `--tls-*` flags;
//! every server and client of the process then uses them. docs/DISTRIBUTED.md, "Security".

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

// ---------------------------------------------------------------------------------------
// Bearer tokens.

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Everything (the learner, an operator, `escape status`).
    Full,
    /// What an actor, an evaluator or a robot needs: insert transitions, read the replay's
    /// info, follow and fetch weights, report a refusal, ask for an action, read status.
    /// Not: sample the table, update priorities, force a checkpoint.
    Actor,
}

impl Scope {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "full" => Some(Self::Full),
            "actor" => Some(Self::Actor),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::Actor => "actor",
        }
    }
}

/// The tokens of a process: the one its clients send (the file's first token) and every
/// one its servers accept, with its scope.
#[derive(Debug, Clone)]
pub struct Tokens {
    own: String,
    accepted: Vec<(String, Scope)>,
}

static TOKENS: OnceLock<Tokens> = OnceLock::new();
/// Requests refused for a missing or wrong token (UNAUTHENTICATED).
pub static UNAUTHENTICATED: AtomicU64 = AtomicU64::new(0);
/// Requests refused because the token's scope does not allow them (PERMISSION_DENIED).
pub static PERMISSION_DENIED: AtomicU64 = AtomicU64::new(0);

fn valid_token(t: &str) -> bool {
    (16..=4096).contains(&t.len()) && t.bytes().all(|b| b.is_ascii_graphic())
}

/// Reads a token file: one token a line, `TOKEN` or `TOKEN SCOPE` (scope `full`, the
/// default, or `actor`); blank lines and lines starting with `#` are skipped. A token is 16
/// to 4096 printable characters without spaces. The first token is the one this process's
/// clients send; its servers accept every token of the file. A one-line file shared by
/// every role is the simple case; docs/DISTRIBUTED.md shows scoped files.
pub fn read_token_file(path: &Path) -> Result<Tokens, TokenFileError> {
    let text = std::fs::read_to_string(path)
        .map_err(|error| TokenFileError::Read { path: path.to_path_buf(), error })?;
    parse_tokens(&text).map_err(|problem| TokenFileError::Parse { path: path.to_path_buf(), problem })
}

/// Why a token file was refused ([`read_token_file`]): it could not be read, or a line of
/// it is not a token ([`TokensError`]). Both name the file as `--token-file` gave it.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("--token-file {}: {error}", path.display())]
    Read { path: PathBuf, error: std::io::Error },
    #[error("--token-file {}: {problem}", path.display())]
    Parse { path: PathBuf, problem: TokensError },
}

/// What is wrong with a token file's text ([`parse_tokens`]), by line (counted from 1).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TokensError {
    #[error("line {line}: scope {scope:?} is not `full` or `actor`")]
    Scope { line: usize, scope: String },
    #[error("line {line}: words after the scope (a line is `TOKEN` or `TOKEN SCOPE`)")]
    WordsAfterScope { line: usize },
    #[error(
        "line {line}: a token must be 16 to 4096 printable characters without spaces \
         (e.g. `escape certs --token`, or `head -c 32 /dev/urandom | base64 > token`)"
    )]
    Token { line: usize },
    #[error("no token in the file (one token a line: `TOKEN` or `TOKEN SCOPE`)")]
    Empty,
}

/// [`read_token_file`] on the file's text.
pub fn parse_tokens(text: &str) -> Result<Tokens, TokensError> {
    let mut accepted = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let token = words.next().unwrap_or("");
        let scope = match words.next() {
            None => Scope::Full,
            Some(s) => Scope::parse(s)
                .ok_or_else(|| TokensError::Scope { line: i + 1, scope: s.chars().take(40).collect() })?,
        };
        if words.next().is_some() {
            return Err(TokensError::WordsAfterScope { line: i + 1 });
        }
        if !valid_token(token) {
            return Err(TokensError::Token { line: i + 1 });
        }
        accepted.push((token.to_string(), scope));
    }
    let Some((own, _)) = accepted.first().cloned() else {
        return Err(TokensError::Empty);
    };
    Ok(Tokens { own, accepted })
}

/// Sets this process's tokens: its servers then refuse requests without one of them
/// (UNAUTHENTICATED, counted), gRPC health and reflection excepted, and its clients send
/// the first (`authorization: Bearer <token>`). Set once, before any server or client starts.
pub fn set_token(tokens: Tokens) {
    let _ = TOKENS.set(tokens);
}

/// Whether this process has a token.
pub fn has_token() -> bool {
    TOKENS.get().is_some()
}

/// Constant-time comparison (a wrong token takes as long as a right one).
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

type Check = fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>;
/// A service behind the token check.
pub type Guarded<S> = tonic::service::interceptor::InterceptedService<S, Check>;
/// A channel that sends the token.
pub type AuthChannel = tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Check>;

fn check_token(mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    let Some(tokens) = TOKENS.get() else { return Ok(req) };
    let given = req
        .metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    let Some(given) = given else {
        UNAUTHENTICATED.fetch_add(1, Ordering::Relaxed);
        return Err(tonic::Status::unauthenticated(
            "no bearer token: this server needs `authorization: Bearer <token>` (escape: --token-file)",
        ));
    };
    // Every token is compared, so the time taken does not tell which one matched.
    let mut scope = None;
    for (t, s) in &tokens.accepted {
        if same(given.as_bytes(), t.as_bytes()) && scope.is_none() {
            scope = Some(*s);
        }
    }
    match scope {
        Some(s) => {
            req.extensions_mut().insert(s);
            Ok(req)
        }
        None => {
            UNAUTHENTICATED.fetch_add(1, Ordering::Relaxed);
            Err(tonic::Status::unauthenticated("the bearer token is wrong"))
        }
    }
}

/// Refuses (PERMISSION_DENIED, counted) a request whose token's scope is not `full`; `what`
/// names the call. Without tokens everything is allowed.
pub fn require_full<T>(req: &tonic::Request<T>, what: &str) -> Result<(), tonic::Status> {
    if !has_token() {
        return Ok(());
    }
    match req.extensions().get::<Scope>() {
        Some(Scope::Full) => Ok(()),
        other => {
            PERMISSION_DENIED.fetch_add(1, Ordering::Relaxed);
            let scope = other.map_or("none", |s| s.name());
            Err(tonic::Status::permission_denied(format!(
                "{what} needs a token of scope `full`; this one's scope is `{scope}` (an actor's token may \
                 insert and read weights, not sample, update priorities or checkpoint)"
            )))
        }
    }
}

fn add_token(mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    if let Some(tokens) = TOKENS.get() {
        let v = format!("Bearer {}", tokens.own)
            .parse()
            .map_err(|_| tonic::Status::internal("the token is not a header value"))?;
        req.metadata_mut().insert("authorization", v);
    }
    Ok(req)
}

/// `svc` behind the token check (a no-op without a token).
pub fn guarded<S>(svc: S) -> Guarded<S> {
    tonic::service::interceptor::InterceptedService::new(svc, check_token as Check)
}

/// `ch` sending this process's token (none without one).
pub fn authed(ch: tonic::transport::Channel) -> AuthChannel {
    tonic::service::interceptor::InterceptedService::new(ch, add_token as Check)
}

// ---------------------------------------------------------------------------------------
// TLS.

/// The TLS files of a process (the global `--tls-*` flags).
#[derive(Debug, Clone, Default)]
pub struct TlsFiles {
    /// This process's certificate (PEM, the chain): its servers serve TLS with it, and its
    /// clients present it where a server asks for a client certificate.
    pub cert: Option<PathBuf>,
    /// The private key of `cert` (PEM).
    pub key: Option<PathBuf>,
    /// The CA (PEM) that signed the servers this process connects to: its clients then
    /// speak TLS and check the server's name against its certificate.
    pub ca: Option<PathBuf>,
    /// Mutual TLS: its servers accept only clients whose certificate this CA (PEM) signed.
    pub client_ca: Option<PathBuf>,
}

struct Tls {
    server: Option<ServerTlsConfig>,
    client: Option<ClientTlsConfig>,
    mode: TlsMode,
}

/// What this process's servers serve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TlsMode {
    Plaintext,
    Tls,
    /// TLS, and only to clients with a certificate the client CA signed.
    Mutual,
}

impl TlsMode {
    /// As `escape status` shows it (`tls`): 0, 1 or 2.
    pub fn level(self) -> f64 {
        match self {
            Self::Plaintext => 0.0,
            Self::Tls => 1.0,
            Self::Mutual => 2.0,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Plaintext => "plaintext",
            Self::Tls => "TLS",
            Self::Mutual => "mutual TLS",
        }
    }
}

static TLS: OnceLock<Tls> = OnceLock::new();

/// Why this process's TLS could not be set ([`set_tls`]): each names the flag and the file.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A file that cannot be read.
    #[error("{flag} {}: {error}", path.display())]
    Unreadable { flag: &'static str, path: PathBuf, error: std::io::Error },
    /// A file that is not PEM with the block it should hold.
    #[error("{flag} {}: not a PEM file with a {what} (`-----BEGIN {what}-----`; `escape certs` writes them)", path.display())]
    NotPem { flag: &'static str, path: PathBuf, what: &'static str },
    /// A flag given without the one it needs.
    #[error("{flag} needs {needs}")]
    Needs { flag: &'static str, needs: &'static str },
    /// The key is not the certificate's.
    #[error("--tls-key is not the private key of --tls-cert")]
    KeyMismatch,
    /// rustls refused what the files hold (the flags and the causes).
    #[error("{flags}: {causes}")]
    Refused { flags: &'static str, causes: String },
}

fn read_pem(flag: &'static str, path: &Path, what: &'static str) -> Result<Vec<u8>, TlsError> {
    let bytes = std::fs::read(path).map_err(|error| TlsError::Unreadable {
        flag,
        path: path.to_path_buf(),
        error,
    })?;
    let text = String::from_utf8_lossy(&bytes);
    if !text.contains("-----BEGIN ") || !text.contains(what) {
        return Err(TlsError::NotPem { flag, path: path.to_path_buf(), what });
    }
    Ok(bytes)
}

/// Checks the files and sets this process's TLS: with `cert` and `key` its servers serve
/// only TLS (with `client_ca`, only to clients with a certificate it signed); with `ca` its
/// clients speak only TLS (`https://`), presenting `cert` if given. Set once, before any
/// server or client starts. The error names the flag and the file.
pub fn set_tls(files: &TlsFiles) -> Result<(), TlsError> {
    let identity = match (&files.cert, &files.key) {
        (Some(c), Some(k)) => Some(Identity::from_pem(
            read_pem("--tls-cert", c, "CERTIFICATE")?,
            read_pem("--tls-key", k, "PRIVATE KEY")?,
        )),
        (None, None) => None,
        (Some(_), None) => {
            return Err(TlsError::Needs {
                flag: "--tls-cert",
                needs: "--tls-key (the certificate's private key)",
            });
        }
        (None, Some(_)) => {
            return Err(TlsError::Needs {
                flag: "--tls-key",
                needs: "--tls-cert (the certificate of the key)",
            });
        }
    };
    let server = match (&identity, &files.client_ca) {
        (Some(id), ca) => {
            let mut s = ServerTlsConfig::new().identity(id.clone());
            if let Some(ca) = ca {
                s = s.client_ca_root(Certificate::from_pem(read_pem("--tls-client-ca", ca, "CERTIFICATE")?));
            }
            // Parses the certificate and key now, so that a bad file stops the process at start.
            tonic::transport::Server::builder().tls_config(s.clone()).map_err(|e| {
                match source_chain(&e) {
                    c if c.contains("KeyMismatch") => TlsError::KeyMismatch,
                    causes => TlsError::Refused { flags: "--tls-cert / --tls-key", causes },
                }
            })?;
            Some(s)
        }
        (None, Some(_)) => {
            return Err(TlsError::Needs {
                flag: "--tls-client-ca",
                needs: "--tls-cert and --tls-key (mutual TLS is TLS first)",
            });
        }
        (None, None) => None,
    };
    let client = match &files.ca {
        Some(ca) => {
            let mut c = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem(
                "--tls-ca",
                ca,
                "CERTIFICATE",
            )?));
            if let Some(id) = identity {
                c = c.identity(id);
            }
            tonic::transport::Endpoint::from_static("https://localhost")
                .tls_config(c.clone())
                .map_err(|e| TlsError::Refused { flags: "--tls-ca", causes: source_chain(&e) })?;
            Some(c)
        }
        None => None,
    };
    let mode = match (&server, &files.client_ca) {
        (None, _) => TlsMode::Plaintext,
        (Some(_), None) => TlsMode::Tls,
        (Some(_), Some(_)) => TlsMode::Mutual,
    };
    let _ = TLS.set(Tls { server, client, mode });
    Ok(())
}

/// An error with its causes, `: `-separated.
pub fn source_chain(e: &dyn std::error::Error) -> String {
    with_causes(e.to_string(), e)
}

/// `head`, then each cause of `e` that `head` and the causes before it do not already say.
pub fn with_causes(mut head: String, e: &dyn std::error::Error) -> String {
    let mut cur = e.source();
    while let Some(c) = cur {
        let text = c.to_string();
        if !head.contains(&text) {
            head.push_str(&format!(": {text}"));
        }
        cur = c.source();
    }
    head
}

/// The server TLS of this process, if it serves TLS.
pub fn server_tls() -> Option<ServerTlsConfig> {
    TLS.get().and_then(|t| t.server.clone())
}

/// The client TLS of this process, if its clients speak TLS.
pub fn client_tls() -> Option<ClientTlsConfig> {
    TLS.get().and_then(|t| t.client.clone())
}

/// Whether this process's clients speak TLS.
pub fn tls_client() -> bool {
    TLS.get().is_some_and(|t| t.client.is_some())
}

/// What this process's servers serve.
pub fn tls_server() -> TlsMode {
    TLS.get().map_or(TlsMode::Plaintext, |t| t.mode)
}

/// This process's security in words, for a benchmark's header: "plaintext, no token",
/// "mutual TLS, bearer token", ...
pub fn describe() -> String {
    format!("{}, {}", tls_server().name(), if has_token() { "bearer token" } else { "no token" })
}

/// A warning when a gRPC server listens beyond loopback without TLS or without a token:
/// anyone who reaches the port can then do what the missing part would have stopped.
pub fn warn_if_exposed(addr: SocketAddr) {
    if addr.ip().is_loopback() {
        return;
    }
    let mode = tls_server();
    match (mode != TlsMode::Plaintext, has_token()) {
        // With mutual TLS only holders of a certificate the CA signed get a call through.
        (true, true) => {}
        (true, false) if mode == TlsMode::Mutual => {}
        (false, true) => tracing::warn!(
            "gRPC on {addr} is plaintext and reachable beyond this machine: the token and everything \
             else can be read on the network (--tls-cert/--tls-key; docs/DISTRIBUTED.md, Security)"
        ),
        (true, false) => tracing::warn!(
            "gRPC on {addr} has TLS but no token and no client CA: any client that reaches it may call it \
             (--token-file or --tls-client-ca; docs/DISTRIBUTED.md, Security)"
        ),
        (false, false) => tracing::warn!(
            "gRPC on {addr} is plaintext, without a token, and reachable beyond this machine: anyone who \
             reaches it can insert, sample, checkpoint and read weights (--tls-cert/--tls-key, --token-file; \
             docs/DISTRIBUTED.md, Security)"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each refusal of the TLS files is its own variant, naming the flag and the file; none
    /// sets this process's TLS (the checks come before the one `set`).
    #[test]
    fn tls_files_are_refused_by_kind() {
        let dir = std::env::temp_dir().join(format!("escape-tls-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let files = |cert: Option<&Path>, key: Option<&Path>, client_ca: Option<&Path>| TlsFiles {
            cert: cert.map(Path::to_path_buf),
            key: key.map(Path::to_path_buf),
            ca: None,
            client_ca: client_ca.map(Path::to_path_buf),
        };
        let e = set_tls(&files(Some(&junk), None, None)).unwrap_err();
        assert!(matches!(e, TlsError::Needs { flag: "--tls-cert", .. }), "{e}");
        let e = set_tls(&files(None, None, Some(&junk))).unwrap_err();
        assert!(matches!(e, TlsError::Needs { flag: "--tls-client-ca", .. }), "{e}");
        let e = set_tls(&files(Some(&junk), Some(&junk), None)).unwrap_err();
        assert!(matches!(e, TlsError::NotPem { flag: "--tls-cert", what: "CERTIFICATE", .. }), "{e}");
        assert!(e.to_string().contains("junk.pem: not a PEM file with a CERTIFICATE"), "{e}");
        let missing = dir.join("missing.pem");
        let e = set_tls(&files(Some(&missing), Some(&junk), None)).unwrap_err();
        assert!(matches!(e, TlsError::Unreadable { flag: "--tls-cert", .. }), "{e}");
        assert!(TLS.get().is_none(), "nothing refused was set");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn token_files_take_scopes_and_name_bad_lines() {
        let t = parse_tokens("# cluster\nabcdefghijklmnop0123\n\nqrstuvwxyz0123456789 actor\n").unwrap();
        assert_eq!(t.own, "abcdefghijklmnop0123");
        assert_eq!(t.accepted[1], ("qrstuvwxyz0123456789".to_string(), Scope::Actor));
        assert!(
            parse_tokens("abcdefghijklmnop0123 admin\n")
                .unwrap_err()
                .to_string()
                .contains("line 1: scope \"admin\"")
        );
        assert_eq!(parse_tokens("short\n").unwrap_err(), TokensError::Token { line: 1 });
        assert!(parse_tokens("short\n").unwrap_err().to_string().contains("16 to 4096"));
        assert!(
            parse_tokens("abcdefghijklmnop0123 actor x\n")
                .unwrap_err()
                .to_string()
                .contains("words after the scope")
        );
        assert_eq!(parse_tokens("# only a comment\n").unwrap_err(), TokensError::Empty);
    }
}
