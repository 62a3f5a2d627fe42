//! A misbehaving Valhalla for the fault tests: an HTTP server on a free
//! 127.0.0.1 port that forwards to a real Valhalla, or does something wrong
//! instead — for every request, or only for those whose body contains a
//! given string (so one route fails and the others do not).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Clone, Debug)]
pub enum Fault {
    Pass,
    /// Answer with this status and a Valhalla-style error body.
    Status(u16, &'static str),
    /// Wait this long, then forward.
    Slow(Duration),
    /// Forward; answer 200 with the first half of the real body.
    Truncate,
    /// Answer 200 with bytes that are not JSON.
    Garbage,
    /// Forward; remove every object member with this name.
    Omit(&'static str),
    /// Announce a longer body than is sent, then close.
    ShortBody,
    /// Close the connection without answering.
    Close,
}

type Hook = Box<dyn FnOnce() + Send>;

pub struct State {
    pub upstream: Mutex<String>,
    pub fault: Mutex<Fault>,
    /// Apply the fault only to requests whose body contains this.
    pub only: Mutex<Option<String>>,
    /// Called once, on the first request the fault applies to, before it is handled.
    pub hook: Mutex<Option<Hook>>,
    pub requests: AtomicUsize,
    pub faulted: AtomicUsize,
}

pub struct Proxy {
    pub url: String,
    pub state: Arc<State>,
}

impl Proxy {
    pub fn start(upstream: &str) -> Proxy {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", l.local_addr().unwrap());
        let state = Arc::new(State {
            upstream: Mutex::new(upstream.to_string()),
            fault: Mutex::new(Fault::Pass),
            only: Mutex::new(None),
            hook: Mutex::new(None),
            requests: AtomicUsize::new(0),
            faulted: AtomicUsize::new(0),
        });
        let st = state.clone();
        std::thread::spawn(move || {
            for conn in l.incoming().flatten() {
                let st = st.clone();
                std::thread::spawn(move || {
                    let _ = handle(conn, &st);
                });
            }
        });
        Proxy { url, state }
    }

    pub fn set(&self, fault: Fault, only: Option<&str>) {
        *self.state.fault.lock().unwrap() = fault;
        *self.state.only.lock().unwrap() = only.map(str::to_string);
        self.state.faulted.store(0, Ordering::SeqCst);
    }

    pub fn set_upstream(&self, url: &str) {
        *self.state.upstream.lock().unwrap() = url.to_string();
    }

    pub fn on_first_fault(&self, f: impl FnOnce() + Send + 'static) {
        *self.state.hook.lock().unwrap() = Some(Box::new(f));
    }

    pub fn faulted(&self) -> usize {
        self.state.faulted.load(Ordering::SeqCst)
    }
}

fn respond(s: &mut TcpStream, status: u16, body: &[u8]) -> std::io::Result<()> {
    write!(s, "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len())?;
    s.write_all(body)?;
    s.flush()
}

/// Forward to the real server; `None` when it cannot be reached.
fn forward(st: &State, path: &str, body: &[u8]) -> Option<(u16, Vec<u8>)> {
    let url = format!("{}{path}", st.upstream.lock().unwrap());
    let c = reqwest::blocking::Client::builder().timeout(Duration::from_secs(60)).build().ok()?;
    let r = c.post(url).header("content-type", "application/json").body(body.to_vec()).send().ok()?;
    let status = r.status().as_u16();
    Some((status, r.bytes().ok()?.to_vec()))
}

fn omit(v: &mut serde_json::Value, name: &str) {
    match v {
        serde_json::Value::Object(m) => {
            m.remove(name);
            m.values_mut().for_each(|x| omit(x, name));
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(|x| omit(x, name)),
        _ => {}
    }
}

fn handle(conn: TcpStream, st: &State) -> std::io::Result<()> {
    let mut r = BufReader::new(conn.try_clone()?);
    let mut s = conn;
    let mut line = String::new();
    r.read_line(&mut line)?;
    let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let mut len = 0usize;
    loop {
        let mut h = String::new();
        if r.read_line(&mut h)? == 0 || h == "\r\n" {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().unwrap_or(0);
            }
        }
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body)?;
    st.requests.fetch_add(1, Ordering::SeqCst);
    let applies = match &*st.only.lock().unwrap() {
        None => true,
        Some(sub) => String::from_utf8_lossy(&body).contains(sub.as_str()),
    };
    let fault = if applies { st.fault.lock().unwrap().clone() } else { Fault::Pass };
    if applies && (!matches!(fault, Fault::Pass) || st.hook.lock().unwrap().is_some()) {
        st.faulted.fetch_add(1, Ordering::SeqCst);
    }
    if applies {
        let hook = st.hook.lock().unwrap().take();
        if let Some(h) = hook {
            h();
        }
    }
    let pass = |s: &mut TcpStream| -> std::io::Result<()> {
        match forward(st, &path, &body) {
            Some((code, b)) => respond(s, code, &b),
            None => Ok(()), // the real server is gone: so is the answer
        }
    };
    match fault {
        Fault::Pass => pass(&mut s),
        Fault::Status(code, msg) => {
            respond(&mut s, code, format!("{{\"error_code\": 171, \"error\": \"{msg}\", \"status_code\": {code}}}").as_bytes())
        }
        Fault::Slow(d) => {
            std::thread::sleep(d);
            pass(&mut s)
        }
        Fault::Truncate => match forward(st, &path, &body) {
            Some((_, b)) => respond(&mut s, 200, &b[..b.len() / 2]),
            None => Ok(()),
        },
        Fault::Garbage => respond(&mut s, 200, b"\x00\x13<html>upstream overloaded</html>"),
        Fault::Omit(name) => match forward(st, &path, &body) {
            Some((code, b)) => {
                let mut v: serde_json::Value = serde_json::from_slice(&b).unwrap_or_default();
                omit(&mut v, name);
                respond(&mut s, code, &serde_json::to_vec(&v).unwrap())
            }
            None => Ok(()),
        },
        Fault::ShortBody => {
            write!(s, "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{\"shape\": \"")?;
            s.flush()
        }
        Fault::Close => Ok(()),
    }
}
