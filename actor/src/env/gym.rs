//! `gym:<ID>`: any Python gymnasium env with Box spaces, stepped through a small server
//! (`actor/python/gym_server.py`, embedded in the binary) that this process starts itself.
//!
//! Transport: the child's stdin and stdout, length-prefixed binary frames of raw float64.
//! Pipes need no port, no address and no discovery, die with the actor, and cost one write
//! and one read per step; floats go as bytes, so nothing is rounded on the way (the Hopper-v4
//! parity test depends on it). `--env-config` keys are passed to `gymnasium.make` as keyword
//! arguments (a value that parses as JSON is passed as that JSON: `config={"action": …}`),
//! except `python` (the interpreter; default `$SS_PYTHON`, else `python3`), `modules`
//! (comma-separated modules to import first, e.g. `highway_env`, which registers its envs) and
//! `pin` (true by default: the server and the thread that steps it share one core; on this
//! project's 2-core VM a wake-up across cores cost about 200 µs a step, so Hopper-v4 ran at
//! 3.4k steps/s unpinned and 9.9k pinned, against 11.1k in Python directly).
//!
//! The time limit is kept here, where `set_state` and checkpoints see it; the server lifts
//! gymnasium's TimeLimit. A server that dies is a transient error: the next reset starts a
//! new one.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

use proto::{BoxSpace, EnvSpec};
use serde::Deserialize;

use super::options::EnvConfig;
use super::{Env, EnvError, EnvSnapshot, PhysicsState, Step, check_action};

pub const PREFIX: &str = "gym:";
const SERVER: &str = include_str!("../../python/gym_server.py");
/// Lines of the server's stderr an error quotes.
const TAIL_LINES: usize = 20;
/// Episodes of an env without a time limit of its own (highway-env ends its own by `duration`).
const NO_LIMIT: u32 = 1_000_000;

#[derive(Clone, Debug)]
pub struct GymOptions {
    pub id: String,
    pub python: PathBuf,
    pub modules: Vec<String>,
    pub pin: bool,
    pub kwargs: serde_json::Map<String, serde_json::Value>,
}

impl GymOptions {
    /// `name` is `gym:<ID>`.
    pub fn parse(name: &str, config: &EnvConfig) -> Result<Self, EnvError> {
        let id =
            name.strip_prefix(PREFIX).filter(|id| !id.is_empty()).ok_or_else(|| EnvError::UnknownEnv { name: name.into() })?;
        let mut o = Self {
            id: id.to_string(),
            python: std::env::var_os("SS_PYTHON").map_or_else(|| PathBuf::from("python3"), PathBuf::from),
            modules: Vec::new(),
            pin: true,
            kwargs: Default::default(),
        };
        for (key, value) in config.iter() {
            match key {
                "python" => o.python = PathBuf::from(value),
                "modules" => o.modules = value.split(',').map(str::trim).filter(|m| !m.is_empty()).map(String::from).collect(),
                "pin" => {
                    o.pin = value.parse().map_err(|_| EnvError::Option {
                        env: "gym",
                        key: "pin".into(),
                        message: format!("'{value}': expected true or false"),
                    })?
                }
                _ => {
                    let v = serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
                    o.kwargs.insert(key.to_string(), v);
                }
            }
        }
        Ok(o)
    }
}

#[derive(Deserialize)]
struct Hello {
    obs_dim: usize,
    /// None where some bound is infinite.
    obs_low: Option<Vec<f64>>,
    obs_high: Option<Vec<f64>>,
    act_low: Vec<f64>,
    act_high: Vec<f64>,
    max_episode_steps: Option<u32>,
    has_state: bool,
}

struct Server {
    child: Child,
    input: BufWriter<ChildStdin>,
    output: BufReader<ChildStdout>,
    stderr: Arc<Mutex<VecDeque<String>>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.input.write_all(b"q\0\0\0\0").and_then(|_| self.input.flush());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct GymEnv {
    opts: GymOptions,
    name: String,
    spec: EnvSpec,
    server: Option<Server>,
    has_state: bool,
    obs: Vec<f64>,
    state: PhysicsState,
    elapsed: u32,
    buf: Vec<u8>,
}

fn err(env: &str, message: impl Into<String>) -> EnvError {
    EnvError::Bridge { env: env.to_string(), message: message.into(), transient: false }
}

/// Puts the server on the core this thread runs on, and keeps this thread there: every step is
/// a ping-pong between the two, and on a VM an idle core wakes slowly. Best effort: where the
/// calls fail (another OS, a restricted container) both just run unpinned.
fn pin_next_to_this_thread(child: u32) {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on a zeroed cpu_set_t that lives across them; no pointers kept.
    unsafe {
        let cpu = libc::sched_getcpu();
        if cpu < 0 {
            return;
        }
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu as usize, &mut set);
        let size = std::mem::size_of::<libc::cpu_set_t>();
        if libc::sched_setaffinity(0, size, &set) == 0 {
            libc::sched_setaffinity(child as libc::pid_t, size, &set);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = child;
}

/// The server script on disk, written once per content (the binary carries it).
fn script() -> std::io::Result<PathBuf> {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    SERVER.hash(&mut h);
    let path = std::env::temp_dir().join(format!("ss-gym-server-{:016x}.py", h.finish()));
    if !path.is_file() {
        let tmp = path.with_extension(format!("{}.tmp", std::process::id()));
        std::fs::write(&tmp, SERVER)?;
        std::fs::rename(&tmp, &path)?;
    }
    Ok(path)
}

impl GymEnv {
    /// Starts the server and reads the env's spaces from its hello.
    pub fn new(opts: GymOptions) -> Result<Self, EnvError> {
        let name = format!("{PREFIX}{}", opts.id);
        let mut env = Self {
            spec: EnvSpec {
                id: name.clone(),
                observation: BoxSpace::unbounded(0),
                action: BoxSpace::unbounded(0),
                max_episode_steps: 0,
            },
            name,
            opts,
            server: None,
            has_state: false,
            obs: Vec::new(),
            state: PhysicsState { qpos: Vec::new(), qvel: Vec::new() },
            elapsed: 0,
            buf: Vec::new(),
        };
        let hello = env.start()?;
        let bounds = |low: Vec<f64>, high: Vec<f64>, what: &str| {
            BoxSpace::new(low, high).map_err(|e| err(&env.name, format!("the {what} space: {e}")))
        };
        let observation = match (hello.obs_low, hello.obs_high) {
            (Some(low), Some(high)) => bounds(low, high, "observation")?,
            _ => BoxSpace::unbounded(hello.obs_dim),
        };
        let action = bounds(hello.act_low, hello.act_high, "action")?;
        // The warm-up draws uniformly inside the box and the policy maps tanh onto it: both need
        // a width that is a finite number.
        if let Some(i) = (0..action.dim()).find(|&i| !(action.high()[i] - action.low()[i]).is_finite()) {
            return Err(err(
                &env.name,
                format!(
                    "the action space: dimension {i} spans [{}, {}], wider than an f64 holds",
                    action.low()[i],
                    action.high()[i]
                ),
            ));
        }
        env.spec =
            EnvSpec { id: env.name.clone(), observation, action, max_episode_steps: hello.max_episode_steps.unwrap_or(NO_LIMIT) };
        env.has_state = hello.has_state;
        Ok(env)
    }

    /// The server process, while one runs.
    pub fn server_pid(&self) -> Option<u32> {
        self.server.as_ref().map(|s| s.child.id())
    }

    fn start(&mut self) -> Result<Hello, EnvError> {
        let script = script().map_err(|e| err(&self.name, format!("cannot write the server script: {e}")))?;
        let args = serde_json::json!({"id": self.opts.id, "modules": self.opts.modules, "kwargs": self.opts.kwargs});
        let mut child = Command::new(&self.opts.python)
            .arg(&script)
            .arg(args.to_string())
            // Headless: highway-env draws with pygame even when nothing is shown.
            .env("SDL_VIDEODRIVER", "dummy")
            .env("SDL_AUDIODRIVER", "dummy")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                err(&self.name, format!("cannot start {} ({e}); set --env-config python=PATH", self.opts.python.display()))
            })?;
        if self.opts.pin {
            pin_next_to_this_thread(child.id());
        }
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        if let Some(pipe) = child.stderr.take() {
            let tail = stderr.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    tracing::debug!(target: "gym_server", "{line}");
                    let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
                    if t.len() == TAIL_LINES {
                        t.pop_front();
                    }
                    t.push_back(line);
                }
            });
        }
        let (Some(input), Some(output)) = (child.stdin.take(), child.stdout.take()) else {
            return Err(err(&self.name, "the server's pipes were not opened"));
        };
        self.server = Some(Server { child, input: BufWriter::new(input), output: BufReader::new(output), stderr });
        let hello = self.receive()?;
        serde_json::from_slice(&hello).map_err(|e| err(&self.name, format!("the server's hello: {e}")))
    }

    /// One request, one reply (its payload, in `self.buf`'s place).
    fn call(&mut self, op: u8, payload: &[u8]) -> Result<Vec<u8>, EnvError> {
        if self.server.is_none() {
            return Err(EnvError::Bridge {
                env: self.name.clone(),
                message: "the server is not running: reset first".into(),
                transient: true,
            });
        }
        let server = self.server.as_mut().expect("checked above");
        let sent = server
            .input
            .write_all(&[op])
            .and_then(|_| server.input.write_all(&(payload.len() as u32).to_le_bytes()))
            .and_then(|_| server.input.write_all(payload))
            .and_then(|_| server.input.flush());
        if let Err(e) = sent {
            return Err(self.died(&format!("writing to it: {e}")));
        }
        self.receive()
    }

    fn receive(&mut self) -> Result<Vec<u8>, EnvError> {
        let server = self.server.as_mut().expect("only called with a server");
        let mut head = [0u8; 5];
        if let Err(e) = server.output.read_exact(&mut head) {
            return Err(self.died(&format!("reading from it: {e}")));
        }
        let len = u32::from_le_bytes([head[1], head[2], head[3], head[4]]) as usize;
        let mut payload = vec![0u8; len];
        if let Err(e) = server.output.read_exact(&mut payload) {
            return Err(self.died(&format!("reading a {len}-byte reply: {e}")));
        }
        match head[0] {
            b'o' => Ok(payload),
            b'e' => Err(err(&self.name, String::from_utf8_lossy(&payload).trim_end().to_string())),
            other => Err(err(&self.name, format!("the server answered with status byte {other:#04x}"))),
        }
    }

    /// The server is gone: say so with what it last printed, and let the next reset start one.
    fn died(&mut self, what: &str) -> EnvError {
        let mut server = self.server.take().expect("only called with a server");
        let status = server.child.wait().map(|s| s.to_string()).unwrap_or_else(|e| e.to_string());
        std::thread::sleep(std::time::Duration::from_millis(50));
        let tail: Vec<String> = server.stderr.lock().unwrap_or_else(|p| p.into_inner()).iter().cloned().collect();
        EnvError::Bridge {
            env: self.name.clone(),
            message: format!("the Python server died ({status}) {what}; its last words:\n{}", tail.join("\n")),
            transient: true,
        }
    }

    /// Reads obs and (where the env has one) the MuJoCo state from `bytes`.
    fn take_obs(&mut self, bytes: &[u8]) -> Result<(), EnvError> {
        let n = self.spec.observation.dim();
        // Refilled in place: this runs every step.
        let refill = |out: &mut Vec<f64>, b: &[u8]| {
            out.clear();
            out.extend(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))));
        };
        if bytes.len() < 8 * n {
            return Err(err(
                &self.name,
                format!("a reply of {} bytes, expected at least {} for the observation", bytes.len(), 8 * n),
            ));
        }
        refill(&mut self.obs, &bytes[..8 * n]);
        if self.has_state {
            let rest = &bytes[8 * n..];
            let count = |b: &[u8]| b.get(..4).map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")) as usize);
            let nq = count(rest).ok_or_else(|| err(&self.name, "a reply without its state"))?;
            let nv = rest.get(4 + 8 * nq..).and_then(count).ok_or_else(|| err(&self.name, "a reply with a short state"))?;
            if rest.len() != 8 + 8 * (nq + nv) {
                return Err(err(&self.name, "a reply whose state does not match its length"));
            }
            refill(&mut self.state.qpos, &rest[4..4 + 8 * nq]);
            refill(&mut self.state.qvel, &rest[8 + 8 * nq..]);
        }
        Ok(())
    }
}

impl Env for GymEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        if self.server.is_none() {
            self.start()?;
        }
        let mut payload = [0u8; 9];
        payload[0] = seed.is_some() as u8;
        payload[1..].copy_from_slice(&(seed.unwrap_or(0) as i64).to_le_bytes());
        let reply = self.call(b'r', &payload)?;
        self.take_obs(&reply)?;
        self.elapsed = 0;
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        check_action("gym", action, self.spec.action.dim())?;
        self.buf.clear();
        for a in action {
            self.buf.extend_from_slice(&a.to_le_bytes());
        }
        let payload = std::mem::take(&mut self.buf);
        let reply = self.call(b's', &payload);
        self.buf = payload;
        let reply = reply?;
        if reply.len() < 10 {
            return Err(err(&self.name, format!("a step reply of {} bytes", reply.len())));
        }
        let reward = f64::from_le_bytes(reply[..8].try_into().expect("8 bytes"));
        let (terminated, truncated) = (reply[8] != 0, reply[9] != 0);
        self.take_obs(&reply[10..])?;
        self.elapsed = self.elapsed.saturating_add(1);
        let truncated = !terminated && (truncated || self.elapsed >= self.spec.max_episode_steps);
        Ok(Step { obs: &self.obs, reward, terminated, truncated, info: &[] })
    }

    /// The MuJoCo state after the last reply; empty for an env without one.
    fn state(&self) -> PhysicsState {
        self.state.clone()
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        if !self.has_state {
            return Err(err(&self.name, "this env has no MuJoCo state to set"));
        }
        if self.server.is_none() {
            self.reset(None)?;
        }
        let mut payload = Vec::with_capacity(8 + 8 * (state.qpos.len() + state.qvel.len()));
        for part in [&state.qpos, &state.qvel] {
            payload.extend_from_slice(&(part.len() as u32).to_le_bytes());
            part.iter().for_each(|v| payload.extend_from_slice(&v.to_le_bytes()));
        }
        let reply = self.call(b'p', &payload)?;
        self.take_obs(&reply)?;
        self.elapsed = 0;
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    /// Python's RNG stays in Python: a restored episode continues from the same state, and
    /// the resets after it differ from the uninterrupted run's.
    fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            state: self.state.clone(),
            warmstart: Vec::new(),
            elapsed: self.elapsed,
            rng: super::new_rng(),
            frames: Vec::new(),
        }
    }

    /// Without a MuJoCo state the interrupted episode cannot be rebuilt: a new one starts.
    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        if self.has_state {
            self.set_state(&s.state)?;
            self.elapsed = s.elapsed;
        } else {
            tracing::warn!(env = %self.name, "no state to restore; the interrupted episode starts again");
            self.reset(None)?;
        }
        Ok(())
    }
}
