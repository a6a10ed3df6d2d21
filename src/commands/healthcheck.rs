//! `glycemic-cds healthcheck`: asks a running service's `/healthz` and exits 0 when it answers
//! 200, for container health checks in an image without curl. Plain HTTP/1.1 on loopback, by
//! hand: one GET needs no HTTP client crate.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Asks `http://{addr}/healthz`; `Ok(())` on a 200 within `timeout`.
pub fn run(mut addr: SocketAddr, timeout: Duration) -> anyhow::Result<()> {
    // A service bound to every address (0.0.0.0) is asked on loopback.
    if addr.ip().is_unspecified() {
        addr.set_ip(if addr.is_ipv4() {
            std::net::Ipv4Addr::LOCALHOST.into()
        } else {
            std::net::Ipv6Addr::LOCALHOST.into()
        });
    }
    let mut stream = TcpStream::connect_timeout(&addr, timeout)?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(stream, "GET /healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n")?;
    let mut head = [0u8; 64];
    let n = stream.read(&mut head)?;
    let status_line = String::from_utf8_lossy(&head[..n]);
    let status = status_line.split_whitespace().nth(1).unwrap_or("");
    anyhow::ensure!(status == "200", "the service at {addr} answered {status:?} to /healthz");
    Ok(())
}
