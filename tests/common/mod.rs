//! What the process tests share.

/// A loopback port the kernel has just handed out, for a child process to bind. A port
/// derived from anything else (the pid, a constant) can be another socket's ephemeral port.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}
