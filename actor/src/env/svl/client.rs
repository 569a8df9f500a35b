//! One WebSocket connection to the SVL Simulator: a request, then exactly one reply (the
//! protocol has no ids, so nothing may be in flight twice), text frames of JSON.

use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use serde::Deserialize;
use serde_json::{Value, json};
use tungstenite::{Message, WebSocket};

use super::protocol::{Event, Events};

#[derive(Debug, thiserror::Error)]
pub enum SvlError {
    #[error("SVL Simulator at {url}: cannot connect: {message}")]
    Connect { url: String, message: String },
    #[error("SVL Simulator at {url} closed the connection at once: it serves one client, and another one is connected")]
    Busy { url: String },
    #[error("SVL Simulator at {url} went away during '{command}': {message}")]
    Lost { url: String, command: String, message: String },
    #[error("SVL Simulator at {url} did not answer '{command}' within {secs} s")]
    Timeout { url: String, command: String, secs: f64 },
    #[error("SVL Simulator at {url} refused '{command}': {message}")]
    Refused { url: String, command: String, message: String },
    #[error("SVL Simulator at {url} answered '{command}' with {why}: {reply}")]
    Malformed { url: String, command: String, why: String, reply: String },
    #[error("SVL Simulator at {url}: {message}")]
    Setup { url: String, message: String },
}

impl SvlError {
    /// The connection is gone or hangs: a new one may work. A refusal or a reply we cannot
    /// read would only repeat.
    pub fn is_transient(&self) -> bool {
        matches!(self, SvlError::Connect { .. } | SvlError::Busy { .. } | SvlError::Lost { .. } | SvlError::Timeout { .. })
    }
}

/// How much of a bad reply an error quotes.
const QUOTE: usize = 200;

pub struct Client {
    url: String,
    socket: WebSocket<TcpStream>,
    timeout: Duration,
    /// No reply has come yet: a close now is the simulator refusing a second client.
    fresh: bool,
}

impl Client {
    pub fn connect(url: &str, timeout: Duration) -> Result<Self, SvlError> {
        let fail = |message: String| SvlError::Connect { url: url.to_string(), message };
        let uri: tungstenite::http::Uri = url.parse().map_err(|e| fail(format!("not a ws:// address ({e})")))?;
        if uri.scheme_str() != Some("ws") {
            return Err(fail("only ws:// is supported (the simulator serves no TLS)".into()));
        }
        let host = uri.host().ok_or_else(|| fail("no host".into()))?;
        let port = uri.port_u16().unwrap_or(8181);
        let addr =
            (host, port).to_socket_addrs().map_err(|e| fail(e.to_string()))?.next().ok_or_else(|| fail("no address".into()))?;
        let stream = TcpStream::connect_timeout(&addr, timeout).map_err(|e| fail(e.to_string()))?;
        stream
            .set_read_timeout(Some(timeout))
            .and_then(|_| stream.set_write_timeout(Some(timeout)))
            .map_err(|e| fail(e.to_string()))?;
        let _ = stream.set_nodelay(true);
        let (socket, _) = tungstenite::client(url, stream).map_err(|e| fail(format!("WebSocket handshake: {e}")))?;
        Ok(Self { url: url.to_string(), socket, timeout, fresh: true })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// `request` with a longer wait, for the commands that load a map.
    pub fn request_within(&mut self, command: &str, arguments: Value, wait: Duration) -> Result<Value, SvlError> {
        let normal = self.timeout;
        self.set_timeout(wait);
        let out = self.request(command, arguments);
        self.set_timeout(normal);
        out
    }

    fn set_timeout(&mut self, t: Duration) {
        // Only fails for a zero duration, which the options refuse.
        let _ = self.socket.get_ref().set_read_timeout(Some(t));
        self.timeout = t;
    }

    /// Sends `command` and returns its `result`.
    pub fn request(&mut self, command: &str, arguments: Value) -> Result<Value, SvlError> {
        let text = json!({"command": command, "arguments": arguments}).to_string();
        self.send(command, text)?;
        self.reply(command)
    }

    /// Runs the simulation for `time_limit` seconds and returns every event on the way: a run
    /// that events pause is continued until its result is null.
    pub fn run(&mut self, time_limit: f64, time_scale: Option<f64>) -> Result<Vec<Event>, SvlError> {
        let mut result = self.request("simulator/run", json!({"time_limit": time_limit, "time_scale": time_scale}))?;
        let mut events = Vec::new();
        // A simulator that pauses forever is as good as gone; 10 000 batches is far beyond any step.
        for _ in 0..10_000 {
            if result.is_null() {
                return Ok(events);
            }
            let batch = Events::deserialize(&result).map_err(|e| self.malformed("simulator/run", &result.to_string(), e))?;
            events.extend(batch.events);
            // `simulator/continue` is answered by the next batch or the final null.
            result = self.request("simulator/continue", json!({}))?;
        }
        Err(SvlError::Malformed {
            url: self.url.clone(),
            command: "simulator/run".into(),
            why: "no end after 10 000 event batches".into(),
            reply: String::new(),
        })
    }

    fn send(&mut self, command: &str, text: String) -> Result<(), SvlError> {
        self.socket.send(Message::text(text)).map_err(|e| self.lost(command, e))
    }

    fn reply(&mut self, command: &str) -> Result<Value, SvlError> {
        loop {
            let msg = self.socket.read().map_err(|e| self.lost(command, e))?;
            let text = match msg {
                Message::Text(t) => t,
                Message::Binary(b) => {
                    return Err(self.malformed(command, &format!("{} bytes", b.len()), "a binary frame"));
                }
                Message::Close(_) => {
                    return Err(if self.fresh {
                        SvlError::Busy { url: self.url.clone() }
                    } else {
                        SvlError::Lost {
                            url: self.url.clone(),
                            command: command.into(),
                            message: "closed by the simulator".into(),
                        }
                    });
                }
                // Pings are answered by tungstenite itself on the next read or write.
                _ => continue,
            };
            self.fresh = false;
            let value: Value = serde_json::from_str(&text).map_err(|e| self.malformed(command, &text, e))?;
            let Value::Object(mut map) = value else {
                return Err(self.malformed(command, &text, "not a JSON object"));
            };
            if let Some(err) = map.remove("error") {
                let message = err.as_str().map_or_else(|| err.to_string(), str::to_string);
                return Err(SvlError::Refused { url: self.url.clone(), command: command.into(), message });
            }
            return match map.remove("result") {
                Some(result) => Ok(result),
                None => Err(self.malformed(command, &text, "neither 'result' nor 'error'")),
            };
        }
    }

    fn lost(&self, command: &str, e: tungstenite::Error) -> SvlError {
        use std::io::ErrorKind;
        match &e {
            tungstenite::Error::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                SvlError::Timeout { url: self.url.clone(), command: command.into(), secs: self.timeout.as_secs_f64() }
            }
            _ if self.fresh && matches!(e, tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                SvlError::Busy { url: self.url.clone() }
            }
            _ => SvlError::Lost { url: self.url.clone(), command: command.into(), message: e.to_string() },
        }
    }

    pub(super) fn malformed(&self, command: &str, reply: &str, why: impl std::fmt::Display) -> SvlError {
        let mut quoted: String = reply.chars().take(QUOTE).collect();
        if quoted.len() < reply.len() {
            quoted.push('…');
        }
        SvlError::Malformed { url: self.url.clone(), command: command.into(), why: why.to_string(), reply: quoted }
    }
}
