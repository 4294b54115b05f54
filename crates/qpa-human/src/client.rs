//! A minimal blocking HTTP/1.1 client for the page's API (one request per connection): what the tests and
//! scripts use to answer without a browser.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// A response: status code and body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub status: u16,
    pub body: String,
}

/// Send `method path` to `addr` with extra `headers` and an optional body; `Host` is `addr`.
pub fn request(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)], body: Option<&str>) -> std::io::Result<Reply> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    s.set_read_timeout(Some(Duration::from_secs(30)))?;
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    let body = body.unwrap_or("");
    head.push_str(&format!("Content-Length: {}\r\n\r\n", body.len()));
    s.write_all(head.as_bytes())?;
    s.write_all(body.as_bytes())?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw)?;
    let text = String::from_utf8_lossy(&raw);
    let bad = || std::io::Error::new(std::io::ErrorKind::InvalidData, format!("not an HTTP response: {text:.200}"));
    let (head, body) = text.split_once("\r\n\r\n").ok_or_else(bad)?;
    let status = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).ok_or_else(bad)?;
    Ok(Reply { status, body: body.to_string() })
}

/// A running labelling page as the address the trainer prints names it: where it listens and the token
/// every request must carry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Page {
    pub addr: SocketAddr,
    pub token: String,
}

impl Page {
    /// From the page's address, `http://HOST:PORT/?token=TOKEN` (HOST an IP address).
    pub fn from_url(url: &str) -> Option<Page> {
        let rest = url.strip_prefix("http://")?;
        let (host, query) = rest.split_once("/?")?;
        let token = query.split('&').find_map(|kv| kv.strip_prefix("token="))?;
        Some(Page { addr: host.parse().ok()?, token: token.to_string() })
    }

    /// `GET path` with the token.
    pub fn get(&self, path: &str) -> std::io::Result<Reply> {
        request(self.addr, "GET", path, &[("X-Qpa-Token", &self.token)], None)
    }

    /// `POST /api/label` with `{"id": id, "choice": choice}` as JSON, with the token.
    pub fn answer(&self, id: &str, choice: &str) -> std::io::Result<Reply> {
        let body = serde_json::json!({ "id": id, "choice": choice }).to_string();
        request(self.addr, "POST", "/api/label", &[("Content-Type", "application/json"), ("X-Qpa-Token", &self.token)], Some(&body))
    }
}
