//! The labelling page's HTTP server (tiny_http, a few worker threads over one [`Hub`]).
//!
//! Routes: `GET /` the page; `GET /api/state` the [`View`](crate::hub::View) as JSON; `POST /api/label`
//! with `{"id": "<pair id>", "choice": "left" | "right" | "cant_tell"}`; `GET /media/<pair id>/<left|right>`
//! a rendered clip of an open pair. Safety:
//! - every request must carry the random token printed on the terminal in the page's address (`?token=`
//!   or the `X-Qpa-Token` header), else 403 and nothing recorded: on loopback too, where any other user or
//!   program of the machine could otherwise feed the reward model;
//! - it binds 127.0.0.1 unless told otherwise, and there the `Host` header must name the loopback address
//!   as well (a page elsewhere cannot reach it by DNS rebinding); answers must be `application/json` (a
//!   cross-site form cannot post them);
//! - a malformed answer is 400, an unknown pair 404, a second answer to a pair 409; none changes anything;
//! - media are looked up by pair, and the file must resolve inside its run directory ([`resolve_media`]).

use std::io::Read;
use std::net::{IpAddr, SocketAddr};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use serde::Deserialize;
use tiny_http::{Header, Method, Request, Response};

use crate::hub::{Clip, Hub, Refusal};
use crate::store::Choice;
use crate::{HumanError, Result};

const PAGE: &str = include_str!("page.html");
const WORKERS: usize = 4;
/// Largest answer body accepted, in bytes.
const MAX_BODY: usize = 4096;

/// A running page server; dropping it stops the workers.
pub struct PageServer {
    server: Arc<tiny_http::Server>,
    addr: SocketAddr,
    token: String,
    workers: Vec<JoinHandle<()>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Answer {
    id: String,
    choice: Choice,
}

impl PageServer {
    /// Listen on `bind:port` (port 0: any free one), with a fresh random token.
    pub fn start(bind: IpAddr, port: u16, hub: Arc<Hub>) -> Result<Self> {
        let addr = SocketAddr::new(bind, port);
        let server = tiny_http::Server::http(addr).map_err(|e| HumanError::Bind { addr: addr.to_string(), reason: e.to_string() })?;
        let addr = server.server_addr().to_ip().expect("a TCP listener has an IP address");
        let token = random_token()?;
        let server = Arc::new(server);
        let workers = (0..WORKERS)
            .map(|_| {
                let (server, hub, token) = (server.clone(), hub.clone(), token.clone());
                std::thread::spawn(move || {
                    while let Ok(rq) = server.recv() {
                        handle(rq, &hub, addr, &token);
                    }
                })
            })
            .collect();
        Ok(PageServer { server, addr, token, workers })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn token(&self) -> &str {
        &self.token
    }

    /// The page's address to open, with its token. An unspecified bind address
    /// (0.0.0.0) is shown as this host's loopback; other machines use this host's name.
    pub fn url(&self) -> String {
        let host = match self.addr.ip() {
            ip if ip.is_unspecified() => "127.0.0.1".to_string(),
            IpAddr::V6(ip) => format!("[{ip}]"),
            ip => ip.to_string(),
        };
        format!("http://{host}:{}/?token={}", self.addr.port(), self.token)
    }
}

impl Drop for PageServer {
    fn drop(&mut self) {
        for _ in &self.workers {
            self.server.unblock();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// 16 bytes from the OS's random source, as 32 hex digits.
fn random_token() -> Result<String> {
    let path = Path::new("/dev/urandom");
    let mut bytes = [0u8; 16];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut bytes)).map_err(|e| HumanError::io(path, e))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

fn header(name: &str, value: &str) -> Header {
    Header::from_bytes(name.as_bytes(), value.as_bytes()).expect("static header names and values are ASCII")
}

fn header_value<'a>(rq: &'a Request, name: &'static str) -> Option<&'a str> {
    rq.headers().iter().find(|h| h.field.equiv(name)).map(|h| h.value.as_str())
}

fn reply(rq: Request, status: u16, content_type: &str, body: Vec<u8>) {
    let resp = Response::from_data(body)
        .with_status_code(status)
        .with_header(header("Content-Type", content_type))
        .with_header(header("Cache-Control", "no-store"))
        .with_header(header("X-Content-Type-Options", "nosniff"));
    // the client may have gone away; nothing to do about it
    let _ = rq.respond(resp);
}

fn error(rq: Request, status: u16, message: &str) {
    let body = serde_json::json!({ "error": message }).to_string().into_bytes();
    reply(rq, status, "application/json", body);
}

/// Equal-time comparison of the presented token with the expected one.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn query_param<'a>(query: &'a str, key: &str) -> Option<&'a str> {
    query.split('&').find_map(|kv| kv.split_once('=').filter(|(k, _)| *k == key).map(|(_, v)| v))
}

fn handle(mut rq: Request, hub: &Hub, addr: SocketAddr, token: &str) {
    let url = rq.url().to_string();
    let (path, query) = url.split_once('?').unwrap_or((&url, ""));
    let given = header_value(&rq, "X-Qpa-Token").or_else(|| query_param(query, "token"));
    if !given.is_some_and(|g| same(g, token)) {
        return error(rq, 403, "missing or wrong token: open the address printed on the trainer's terminal");
    }
    if addr.ip().is_loopback() {
        let port = addr.port();
        let ok = header_value(&rq, "Host").is_some_and(|h| {
            [format!("127.0.0.1:{port}"), format!("localhost:{port}"), format!("[::1]:{port}")].iter().any(|a| a.eq_ignore_ascii_case(h))
        });
        if !ok {
            return error(rq, 403, "the Host header must be this machine's loopback address");
        }
    }
    let method = rq.method().clone();
    match (method, path) {
        (Method::Get, "/" | "/index.html") => reply(rq, 200, "text/html; charset=utf-8", PAGE.as_bytes().to_vec()),
        (Method::Get, "/api/state") => {
            let body = serde_json::to_vec(&hub.view()).expect("views serialise");
            reply(rq, 200, "application/json", body)
        }
        (Method::Post, "/api/label") => {
            let json = header_value(&rq, "Content-Type")
                .is_some_and(|c| c.split(';').next().is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json")));
            if !json {
                return error(rq, 415, "answers are application/json");
            }
            if rq.body_length().is_some_and(|n| n > MAX_BODY) {
                return error(rq, 413, "answer too large");
            }
            let mut body = Vec::new();
            if rq.as_reader().take(MAX_BODY as u64 + 1).read_to_end(&mut body).is_err() {
                return error(rq, 400, "could not read the answer");
            }
            if body.len() > MAX_BODY {
                return error(rq, 413, "answer too large");
            }
            let answer: Answer = match serde_json::from_slice(&body) {
                Ok(a) => a,
                Err(e) => return error(rq, 400, &format!("malformed answer: {e}")),
            };
            match hub.answer(&answer.id, answer.choice) {
                Ok(Ok(())) => {
                    let body = serde_json::to_vec(&hub.view()).expect("views serialise");
                    reply(rq, 200, "application/json", body)
                }
                Ok(Err(Refusal::UnknownPair)) => error(rq, 404, &format!("no open pair `{}`", answer.id)),
                Ok(Err(Refusal::Duplicate)) => error(rq, 409, &format!("pair `{}` is answered already", answer.id)),
                Err(e) => error(rq, 500, &format!("the answer was not saved: {e}")),
            }
        }
        (Method::Get, p) if p.starts_with("/media/") => {
            let mut parts = p["/media/".len()..].splitn(2, '/');
            let (id, side) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
            let Some((run, clip)) = hub.clip(id, side) else { return error(rq, 404, "no such clip") };
            let (Clip::Strip { file, .. }, Some(root)) = (clip, hub.run_dir(&run)) else { return error(rq, 404, "no such clip") };
            let Some(path) = resolve_media(&root, &file) else { return error(rq, 404, "no such clip") };
            match std::fs::read(&path) {
                Ok(bytes) => reply(rq, 200, content_type(&path), bytes),
                Err(_) => error(rq, 404, "no such clip"),
            }
        }
        (_, "/" | "/index.html" | "/api/state" | "/api/label") => error(rq, 405, "method not allowed"),
        _ => error(rq, 404, "not found"),
    }
}

fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()) {
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        _ => "application/octet-stream",
    }
}

/// `rel` under `root`, if it is a relative path of plain names that resolves (symlinks followed) to a
/// regular file inside `root`; `None` for anything that would leave it.
pub fn resolve_media(root: &Path, rel: &str) -> Option<PathBuf> {
    let rel_path = Path::new(rel);
    if rel.is_empty() || rel.contains('\\') || rel.contains('\0') || !rel_path.components().all(|c| matches!(c, Component::Normal(_))) {
        return None;
    }
    let root = root.canonicalize().ok()?;
    let full = root.join(rel_path).canonicalize().ok()?;
    (full.starts_with(&root) && full.is_file()).then_some(full)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn media_paths_cannot_leave_the_run_directory() {
        let base = tempfile::tempdir().unwrap();
        let run = base.path().join("run");
        std::fs::create_dir_all(run.join("media")).unwrap();
        std::fs::write(run.join("media/a.png"), b"png").unwrap();
        std::fs::write(base.path().join("secret.txt"), b"secret").unwrap();
        std::os::unix::fs::symlink(base.path().join("secret.txt"), run.join("media/link.png")).unwrap();
        assert_eq!(resolve_media(&run, "media/a.png"), Some(run.canonicalize().unwrap().join("media/a.png")));
        for bad in [
            "../secret.txt",
            "media/../../secret.txt",
            "/etc/passwd",
            "media/link.png",
            "media",
            "",
            "./media/a.png",
            "media\\..\\..\\secret.txt",
        ] {
            assert_eq!(resolve_media(&run, bad), None, "{bad}");
        }
    }

    use crate::client::{Page, request};
    use crate::hub::{Pair, SessionRequest};

    fn strip(file: &str) -> Clip {
        Clip::Strip { file: file.into(), frames: 1, width: 1, height: 1 }
    }

    /// A hub with one open two-pair session (asked from a thread) and a server on a free loopback port.
    fn serve(dir: &Path, bind: IpAddr) -> (Arc<Hub>, PageServer, std::thread::JoinHandle<Vec<Vec<Choice>>>) {
        let hub = Arc::new(Hub::new());
        let h = hub.clone();
        let req = SessionRequest {
            run: "run_a".into(),
            seed: 0,
            run_dir: dir.to_path_buf(),
            labels: dir.join("labels.jsonl"),
            session: 1,
            step: 10,
            budget_used: 0,
            budget_max: 2,
            pairs: (0..2)
                .map(|q| Pair { sigma0: vec![q as f32], sigma1: vec![9.0], left: strip("media/a.png"), right: strip("../outside.png") })
                .collect(),
        };
        let asker = std::thread::spawn(move || h.ask(vec![req]).unwrap());
        while hub.view().next.is_none() {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let server = PageServer::start(bind, 0, hub.clone()).unwrap();
        (hub, server, asker)
    }

    /// The page as a client reaches it: from its printed address, on loopback.
    fn page(server: &PageServer) -> Page {
        let mut page = Page::from_url(&server.url()).unwrap();
        page.addr = SocketAddr::new("127.0.0.1".parse().unwrap(), server.addr().port());
        page
    }

    #[test]
    fn bad_submissions_get_a_4xx_and_change_nothing() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("media")).unwrap();
        std::fs::write(dir.path().join("media/a.png"), b"\x89PNG").unwrap();
        let (hub, server, asker) = serve(dir.path(), "127.0.0.1".parse().unwrap());
        let page = page(&server);
        let json = [("Content-Type", "application/json"), ("X-Qpa-Token", server.token())];
        let text = [("Content-Type", "text/plain"), ("X-Qpa-Token", server.token())];
        let post = |body: &str, headers: &[(&str, &str)]| request(page.addr, "POST", "/api/label", headers, Some(body)).unwrap().status;
        let log = dir.path().join("labels.jsonl");
        let lines = || std::fs::read_to_string(&log).unwrap_or_default().lines().count();
        assert_eq!(page.get("/").unwrap().status, 200);
        assert_eq!(post("{\"id\": \"0-0\", \"choice\": \"left\"", &json), 400, "truncated JSON");
        assert_eq!(post("{\"id\": \"0-0\", \"choice\": \"up\"}", &json), 400, "unknown choice");
        assert_eq!(post("{\"id\": \"0-0\", \"choice\": \"left\", \"y\": 1}", &json), 400, "unknown field");
        assert_eq!(post("{\"id\": \"0-0\", \"choice\": \"left\"}", &text), 415);
        assert_eq!(post(&format!("{{\"id\": \"{}\", \"choice\": \"left\"}}", "x".repeat(5000)), &json), 413);
        assert_eq!(page.answer("7-0", "left").unwrap().status, 404, "unknown pair");
        assert_eq!((lines(), hub.view().sessions[0].answered), (0, 0), "nothing changed");
        assert_eq!(page.answer("0-0", "right").unwrap().status, 200);
        assert_eq!(page.answer("0-0", "left").unwrap().status, 409, "duplicate");
        assert_eq!((lines(), hub.view().sessions[0].answered), (1, 1));
        // media: the pair's left clip is inside the run directory, its right one is not
        assert_eq!(page.get("/media/0-1/left").unwrap().status, 200);
        assert_eq!(page.get("/media/0-1/right").unwrap().status, 404);
        assert_eq!(page.get("/media/0-1/../../labels.jsonl").unwrap().status, 404);
        assert_eq!(page.get("/media/0-1/middle").unwrap().status, 404);
        assert_eq!(page.answer("0-1", "cant_tell").unwrap().status, 200);
        assert_eq!(asker.join().unwrap(), vec![vec![Choice::Right, Choice::CantTell]]);
        assert_eq!(page.answer("0-1", "left").unwrap().status, 409, "answered, in a closed session");
        assert_eq!(lines(), 2);
    }

    #[test]
    fn a_foreign_host_header_is_refused_on_loopback() {
        let dir = tempfile::tempdir().unwrap();
        let (_hub, server, _asker) = serve(dir.path(), "127.0.0.1".parse().unwrap());
        let mut s = std::net::TcpStream::connect(server.addr()).unwrap();
        use std::io::Write;
        let rq = format!("GET /api/state HTTP/1.1\r\nHost: evil.example\r\nX-Qpa-Token: {}\r\nConnection: close\r\n\r\n", server.token());
        s.write_all(rq.as_bytes()).unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        assert!(out.starts_with("HTTP/1.1 403"), "{out}");
    }

    #[test]
    fn every_request_needs_the_token_on_loopback_and_on_any_other_address_and_a_refused_answer_records_nothing() {
        for bind in ["127.0.0.1", "0.0.0.0"] {
            let dir = tempfile::tempdir().unwrap();
            let (hub, server, _asker) = serve(dir.path(), bind.parse().unwrap());
            let token = server.token().to_string();
            assert!(server.url().ends_with(&format!("/?token={token}")), "{bind}: {}", server.url());
            let page = page(&server);
            let wrong = Page { addr: page.addr, token: "0".repeat(token.len()) };
            let none = Page { addr: page.addr, token: String::new() };
            for p in [&wrong, &none] {
                assert_eq!(p.get("/").unwrap().status, 403, "{bind}");
                assert_eq!(p.get("/api/state").unwrap().status, 403, "{bind}");
                assert_eq!(p.get("/media/0-0/left").unwrap().status, 403, "{bind}");
                assert_eq!(p.answer("0-0", "left").unwrap().status, 403, "{bind}");
            }
            // no token at all, neither header nor query
            assert_eq!(request(page.addr, "GET", "/api/state", &[], None).unwrap().status, 403, "{bind}");
            let body = r#"{"id": "0-0", "choice": "left"}"#;
            let json = [("Content-Type", "application/json")];
            assert_eq!(request(page.addr, "POST", "/api/label", &json, Some(body)).unwrap().status, 403, "{bind}");
            assert_eq!(hub.view().sessions[0].answered, 0, "{bind}: a refused answer changes nothing");
            assert!(
                !dir.path().join("labels.jsonl").exists() || std::fs::read_to_string(dir.path().join("labels.jsonl")).unwrap().is_empty()
            );
            assert_eq!(request(page.addr, "GET", &format!("/api/state?token={token}"), &[], None).unwrap().status, 200, "{bind}");
            assert_eq!(page.answer("0-0", "left").unwrap().status, 200, "{bind}");
            assert_eq!(hub.view().sessions[0].answered, 1, "{bind}");
        }
    }

    #[test]
    fn tokens_are_random_hex() {
        let (a, b) = (random_token().unwrap(), random_token().unwrap());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
