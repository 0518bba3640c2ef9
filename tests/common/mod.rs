//! What the process tests share. Each test binary compiles this module and uses some of it.
#![allow(dead_code)]

use escape_proto::service::AuthChannel;
use escape_proto::v1::policy_client::PolicyClient;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A loopback port the kernel has just handed out, for a child process to bind. A port
/// derived from anything else (the pid, a constant) can be another socket's ephemeral port.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child process that is killed and reaped when the test lets go of it, passed or failed.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `escape serve` with `args` on a port of its own, checking for new weights every 0.2 s;
/// its port. [`policy_client`] waits for it to answer.
pub fn spawn_serve(args: &[&str]) -> (Killed, u16) {
    let port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["serve", "--listen", &port.to_string(), "--reload-every", "0.2"])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    (Killed(child), port)
}

/// A Policy client of the server on `port`, once it accepts connections (30 s at most).
pub async fn policy_client(port: u16) -> PolicyClient<AuthChannel> {
    let t = Instant::now();
    loop {
        if let Ok(ch) = tonic::transport::Endpoint::from_shared(format!("http://127.0.0.1:{port}"))
            .unwrap()
            .connect()
            .await
        {
            return PolicyClient::new(escape_proto::service::authed(ch));
        }
        assert!(t.elapsed() < Duration::from_secs(30), "the server on port {port} did not come up");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
