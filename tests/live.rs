//! `volcano run --live`: a WebSocket client written here from Foxglove's published protocol
//! (`foxglove.sdk.v1`, the subprotocol of the SDK 0.30 server: the server's JSON `serverInfo` and `advertise`, the client's `subscribe`, binary
//! message frames of opcode 1, subscription id, timestamp and payload) watches the eruption's first 0.3 s. Each
//! output frame's lava point cloud decodes with the SDK's `foxglove.PointCloud` and is byte for byte the
//! snapshot the run's log holds for that time; the mountain comes once; the statistics and the frame transform
//! come every frame.

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::sync::mpsc;
use std::time::Duration;

use foxglove::Decode;
use foxglove::schemas::PointCloud;
use tungstenite::Message;
use tungstenite::client::IntoClientRequest;

use crate::common;

use common::*;

/// What the client saw on each topic: (log time ns, payload).
type Seen = BTreeMap<String, Vec<(u64, Vec<u8>)>>;

/// Connects to `port`, subscribes to every advertised channel, says so on `ready`, and collects messages until
/// the server closes the connection (the run's end) or nothing comes for 20 s.
fn watch(port: u16, ready: mpsc::Sender<()>) -> Seen {
    let stream = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    stream.set_read_timeout(Some(Duration::from_secs(20))).expect("timeout");
    let mut request = format!("ws://127.0.0.1:{port}").into_client_request().expect("request");
    request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().expect("header"));
    let (mut ws, response) = tungstenite::client::client(request, stream).expect("handshake");
    assert_eq!(response.headers().get("Sec-WebSocket-Protocol").and_then(|v| v.to_str().ok()), Some("foxglove.sdk.v1"));
    // serverInfo, then the channels' advertisement.
    let mut topics: BTreeMap<u64, String> = BTreeMap::new();
    while topics.len() < 5 {
        let Message::Text(text) = ws.read().expect("read") else { continue };
        let v: serde_json::Value = serde_json::from_str(&text).expect("json");
        if v["op"] == "advertise" {
            for c in v["channels"].as_array().expect("channels") {
                topics.insert(c["id"].as_u64().expect("id"), c["topic"].as_str().expect("topic").to_string());
            }
        }
    }
    let subs: Vec<serde_json::Value> =
        topics.keys().map(|&id| serde_json::json!({"id": id, "channelId": id})).collect();
    ws.send(Message::Text(serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string().into()))
        .expect("subscribe");
    // Let the subscription reach the server before the run starts.
    std::thread::sleep(Duration::from_millis(300));
    ready.send(()).expect("ready");
    let mut seen = Seen::new();
    loop {
        match ws.read() {
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 1, "message data opcode");
                let sub = u64::from(u32::from_le_bytes(b[1..5].try_into().expect("id")));
                let t = u64::from_le_bytes(b[5..13].try_into().expect("time"));
                seen.entry(topics[&sub].clone()).or_default().push((t, b[13..].to_vec()));
            }
            Ok(Message::Close(_)) | Err(_) => return seen,
            Ok(_) => {}
        }
    }
}

#[test]
fn foxglove_sees_the_run_live_as_the_log_has_it() {
    let mut live = volcano_io::live::LiveSink::start("127.0.0.1", 0, 1).expect("server");
    let port = live.port();
    let (tx, rx) = mpsc::channel();
    let client = std::thread::spawn(move || watch(port, tx));
    rx.recv_timeout(Duration::from_secs(20)).expect("the client subscribed");
    let out = temp_dir("live");
    let settings = [("scene.end_time_s".to_string(), toml::Value::Float(0.3))];
    let input = volcano_run::with_settings(
        &volcano_run::PipelineInput::File(repo().join("pipelines/eruption.toml")),
        &settings,
    )
    .expect("settings");
    let opts =
        volcano_run::RunOptions { out_dir: out.to_path_buf(), threads: Some(2), force: true, ..Default::default() };
    let outcome =
        volcano_run::run_with(&input, &opts, &volcano_core::run::Interrupt::new(), &mut [&mut live]).expect("run");
    drop(live);
    let seen = client.join().expect("client");
    let logged = volcano_io::run_log::read_points(&outcome.log_path, "/volcano/particles/lava").expect("log");
    let lava = &seen["/volcano/particles/lava"];
    assert!(lava.len() >= 3, "lava clouds at {:?}", lava.iter().map(|m| m.0).collect::<Vec<_>>());
    for (t, payload) in lava {
        let pc = PointCloud::decode(payload.as_slice()).expect("a foxglove.PointCloud");
        assert_eq!(pc.frame_id, "scene");
        let names: Vec<&str> = pc.fields.iter().map(|f| f.name.as_str()).collect();
        assert!(names.starts_with(&["x", "y", "z", "id"]) && names.contains(&"temperature"), "{names:?}");
        let snap = logged.iter().find(|s| s.time_ns == *t).unwrap_or_else(|| panic!("no logged snapshot at {t} ns"));
        assert_eq!(pc.point_stride as usize, snap.stride);
        assert!(!pc.data.is_empty());
        assert!(pc.data.as_ref() == snap.data.as_slice(), "the live cloud at {t} ns is not the logged one");
    }
    assert_eq!(seen["/volcano/particles/boundary"].len(), 1, "the static mountain once");
    let frames = seen["/volcano/stats"].len();
    assert!(frames >= lava.len() && seen["/tf"].len() == frames, "stats {frames}, tf {}", seen["/tf"].len());
    let last: serde_json::Value = serde_json::from_slice(&seen["/volcano/stats"][frames - 1].1).expect("json");
    assert!((last["time_s"].as_f64().expect("time") - 0.3).abs() < 1e-9, "{last}");
}
