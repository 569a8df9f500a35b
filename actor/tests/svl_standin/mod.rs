//! A stand-in for the SVL Simulator's WebSocket API (SPEC §7), written from the protocol: one
//! client at a time (a second is closed at once), strict request then reply, `{"error": …}`
//! for unknown commands, runs that pause on events until `simulator/continue`, and a small
//! kinematic world behind it. Unity coordinates: a straight road along +z; our lanes' centres
//! at x = 0 (right) and x = −3.5 (left), the opposite lanes at x = −7 and −10.5 (yaw 180°);
//! a stopped car at (0, 0, 30).

#![allow(dead_code)]

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde_json::{Value, json};
use tungstenite::Message;

const FRAME: f64 = 0.01;
const WHEELBASE: f64 = 2.7;
pub const NPC_Z: f64 = 30.0;

/// What a test can make the stand-in do wrong.
#[derive(Default)]
pub struct Knobs {
    /// Drop the connection, unanswered, when the request count reaches this (once).
    pub drop_at: Option<usize>,
    /// Answer this command with text that is not JSON.
    pub garbage_for: Option<String>,
    /// Answer this command with an object holding neither `result` nor `error`.
    pub empty_for: Option<String>,
}

#[derive(Default)]
struct World {
    scene: Option<String>,
    ego: Option<Ego>,
    next_uid: u32,
    /// Frames left of a run that events paused.
    paused: Option<u32>,
}

#[derive(Clone)]
struct Ego {
    uid: String,
    x: f64,
    z: f64,
    /// Degrees, clockwise from +z.
    yaw: f64,
    speed: f64,
    yaw_rate: f64,
    steering: f64,
    accel: f64,
    collisions: bool,
    touching: bool,
}

pub struct StandIn {
    pub addr: SocketAddr,
    pub knobs: Arc<Mutex<Knobs>>,
    /// Every command received, in order.
    pub log: Arc<Mutex<Vec<String>>>,
    world: Arc<Mutex<World>>,
}

impl StandIn {
    pub fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let s = Self { addr, knobs: Default::default(), log: Default::default(), world: Default::default() };
        let (knobs, log, world) = (s.knobs.clone(), s.log.clone(), s.world.clone());
        let busy = Arc::new(AtomicBool::new(false));
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else { continue };
                if busy.swap(true, Ordering::SeqCst) {
                    // websocket-sharp's one-client server: the second connection is closed at once.
                    std::thread::spawn(move || {
                        if let Ok(mut ws) = tungstenite::accept(stream) {
                            let _ = ws.close(None);
                            let _ = ws.flush();
                        }
                    });
                    continue;
                }
                let (knobs, log, world, busy) = (knobs.clone(), log.clone(), world.clone(), busy.clone());
                std::thread::spawn(move || {
                    serve(stream, &knobs, &log, &world);
                    busy.store(false, Ordering::SeqCst);
                });
            }
        });
        s
    }

    pub fn url(&self) -> String {
        format!("ws://{}/", self.addr)
    }

    pub fn requests(&self) -> usize {
        self.log.lock().unwrap().len()
    }

    pub fn commands(&self) -> Vec<String> {
        self.log.lock().unwrap().clone()
    }
}

fn serve(stream: TcpStream, knobs: &Mutex<Knobs>, log: &Mutex<Vec<String>>, world: &Mutex<World>) {
    let Ok(mut ws) = tungstenite::accept(stream) else { return };
    loop {
        let text = match ws.read() {
            Ok(Message::Text(t)) => t.to_string(),
            Ok(Message::Close(_)) | Err(_) => return,
            Ok(_) => continue,
        };
        let req: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
        let command = req["command"].as_str().unwrap_or("").to_string();
        let n = {
            let mut log = log.lock().unwrap();
            log.push(command.clone());
            log.len()
        };
        let mut k = knobs.lock().unwrap();
        if k.drop_at.is_some_and(|d| n >= d) {
            // Once: the simulator is back for the next connection.
            k.drop_at = None;
            return;
        }
        let reply = if k.garbage_for.as_deref() == Some(command.as_str()) {
            "this is not json".to_string()
        } else if k.empty_for.as_deref() == Some(command.as_str()) {
            "{}".to_string()
        } else {
            drop(k);
            match handle(&mut world.lock().unwrap(), &command, &req["arguments"]) {
                Ok(result) => json!({ "result": result }).to_string(),
                Err(e) => json!({ "error": e }).to_string(),
            }
        };
        if ws.send(Message::text(reply)).is_err() {
            return;
        }
    }
}

fn vec3(x: f64, y: f64, z: f64) -> Value {
    json!({"x": x, "y": y, "z": z})
}

fn state_of(e: &Ego) -> Value {
    let yaw = e.yaw.to_radians();
    json!({
        "transform": {"position": vec3(e.x, 0.0, e.z), "rotation": vec3(0.0, e.yaw, 0.0)},
        "velocity": vec3(e.speed * yaw.sin(), 0.0, e.speed * yaw.cos()),
        "angular_velocity": vec3(0.0, e.yaw_rate, 0.0),
    })
}

fn num(v: &Value, what: &str) -> Result<f64, String> {
    v.as_f64().ok_or_else(|| format!("{what} is not a number"))
}

fn handle(w: &mut World, command: &str, args: &Value) -> Result<Value, String> {
    let ego = |w: &mut World, args: &Value| -> Result<(), String> {
        match (&w.ego, args["uid"].as_str()) {
            (Some(e), Some(uid)) if e.uid == uid => Ok(()),
            _ => Err(format!("Agent '{}' not found", args["uid"])),
        }
    };
    match command {
        "simulator/current_scene" => Ok(w.scene.clone().map_or(Value::Null, Value::String)),
        "simulator/load_scene" => {
            w.scene = Some(args["scene"].as_str().ok_or("scene missing")?.to_string());
            w.ego = None;
            Ok(Value::Null)
        }
        "simulator/reset" => {
            w.ego = None;
            w.paused = None;
            Ok(Value::Null)
        }
        "map/spawn/get" => Ok(json!([{"position": vec3(0.0, 0.0, 0.0), "rotation": vec3(0.0, 0.0, 0.0), "destinations": []}])),
        "simulator/add_agent" => {
            if w.scene.is_none() {
                return Err("no scene loaded".into());
            }
            if args["type"] != json!(1) {
                return Err("only EGO agents here".into());
            }
            let t = &args["state"]["transform"];
            w.next_uid += 1;
            let uid = format!("ego-{}", w.next_uid);
            w.ego = Some(Ego {
                uid: uid.clone(),
                x: num(&t["position"]["x"], "x")?,
                z: num(&t["position"]["z"], "z")?,
                yaw: num(&t["rotation"]["y"], "yaw")?,
                speed: 0.0,
                yaw_rate: 0.0,
                steering: 0.0,
                accel: 0.0,
                collisions: false,
                touching: false,
            });
            Ok(Value::String(uid))
        }
        "agent/on_collision" => {
            ego(w, args)?;
            w.ego.as_mut().unwrap().collisions = true;
            Ok(Value::Null)
        }
        "agent/state/get" => {
            ego(w, args)?;
            Ok(state_of(w.ego.as_ref().unwrap()))
        }
        "agent/state/set" => {
            ego(w, args)?;
            let s = &args["state"];
            let e = w.ego.as_mut().unwrap();
            e.x = num(&s["transform"]["position"]["x"], "x")?;
            e.z = num(&s["transform"]["position"]["z"], "z")?;
            e.yaw = num(&s["transform"]["rotation"]["y"], "yaw")?;
            e.speed = num(&s["velocity"]["x"], "vx")?.hypot(num(&s["velocity"]["z"], "vz")?);
            e.yaw_rate = num(&s["angular_velocity"]["y"], "wy")?;
            Ok(Value::Null)
        }
        "vehicle/apply_control" => {
            ego(w, args)?;
            let c = &args["control"];
            let e = w.ego.as_mut().unwrap();
            e.steering = num(&c["steering"], "steering")?.clamp(-1.0, 1.0);
            e.accel = 3.0 * num(&c["throttle"], "throttle")? - 6.0 * num(&c["braking"], "braking")?;
            Ok(Value::Null)
        }
        "simulator/run" => {
            let frames = (num(&args["time_limit"], "time_limit")? / FRAME).round() as u32;
            Ok(run(w, frames))
        }
        "simulator/continue" => {
            let frames = w.paused.take().unwrap_or(0);
            Ok(run(w, frames))
        }
        "map/point_on_lane" => {
            let x = num(&args["point"]["x"], "x")?;
            let z = num(&args["point"]["z"], "z")?;
            let (cx, yaw) = [(0.0, 0.0), (-3.5, 0.0), (-7.0, 180.0), (-10.5, 180.0)]
                .into_iter()
                .min_by(|a, b| (a.0 - x).abs().total_cmp(&(b.0 - x).abs()))
                .unwrap();
            Ok(json!({"position": vec3(cx, 0.0, z), "rotation": vec3(0.0, yaw, 0.0)}))
        }
        "vehicle/sensors/get" => {
            ego(w, args)?;
            Ok(json!([
                {"uid": "gps-1", "name": "GPS", "type": "gps"},
                {"uid": "cam-1", "name": "Main Camera", "type": "camera", "frequency": 15, "width": 32, "height": 24,
                 "fov": 50, "near_plane": 0.1, "far_plane": 2000, "format": "RGB"}
            ]))
        }
        "sensor/camera/save" => {
            let path = args["path"].as_str().ok_or("path missing")?;
            let e = w.ego.as_ref().ok_or("no ego")?;
            // The frame's colour follows the ego, so a test sees the picture change as it drives.
            let (r, g) = (((e.x + 12.0) * 20.0).clamp(0.0, 255.0) as u8, ((e.z * 8.0).rem_euclid(256.0)) as u8);
            let img = image::RgbImage::from_fn(32, 24, |i, _| image::Rgb([r, g, (i * 8) as u8]));
            img.save_with_format(path, image::ImageFormat::Jpeg).map_err(|e| e.to_string())?;
            Ok(Value::Bool(true))
        }
        _ => Err(format!("Ignoring unknown command '{command}'")),
    }
}

/// Steps the physics `frames` times; stops early with the events that fired.
fn run(w: &mut World, frames: u32) -> Value {
    let Some(e) = w.ego.as_mut() else { return Value::Null };
    for i in 0..frames {
        let x0 = e.x;
        let delta = e.steering * 0.5;
        e.yaw_rate = e.speed / WHEELBASE * delta.tan();
        let yaw = e.yaw.to_radians();
        e.x += e.speed * yaw.sin() * FRAME;
        e.z += e.speed * yaw.cos() * FRAME;
        e.yaw += e.yaw_rate.to_degrees() * FRAME;
        e.speed = (e.speed + e.accel * FRAME).clamp(0.0, 20.0);
        let mut events = Vec::new();
        if (x0 > -1.75) != (e.x > -1.75) {
            events.push(json!({"type": "lane_change", "agent": e.uid}));
        }
        let touching = e.x.abs() < 1.9 && (e.z - NPC_Z).abs() < 4.6;
        if touching && !e.touching && e.collisions {
            events.push(json!({"type": "collision", "agent": e.uid, "other": "npc-1", "contact": vec3(e.x, 0.5, e.z)}));
            e.speed = 0.0;
        }
        e.touching = touching;
        if !events.is_empty() {
            w.paused = Some(frames - i - 1);
            return json!({ "events": events });
        }
    }
    Value::Null
}
