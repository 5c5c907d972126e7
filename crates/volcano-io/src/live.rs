//! `volcano run --live`: the run as it goes, through the Foxglove SDK's WebSocket server, so that Foxglove (open
//! connection, Foxglove WebSocket, `ws://127.0.0.1:8765`) shows it while it runs. Every output frame sends each
//! phase's particles as `foxglove.PointCloud` on `/volcano/particles/<phase>` (the log's packing: position, id
//! and every exported attribute), the frame statistics as JSON on `/volcano/stats`, and the scene's frame in the
//! z-up world on `/tf` (the log's transform, sent every frame so a viewer that connects late gets it too).
//!
//! The mountain is sent when it changes (an evolving mountain's temperatures) and again whenever a viewer
//! subscribes to it, not every frame (54 MB a frame at the paper's scale). The server binds to loopback unless
//! another address is given; a slow viewer loses messages (the SDK's bounded queue), the run never waits for it.
//! The sink uses its own SDK context, so several runs in one process (the tests) do not share channels.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use foxglove::schemas::{FrameTransform, PointCloud};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Channel, Context, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use thiserror::Error;
use volcano_core::pipeline::Pipeline;
use volcano_core::run::{Event, Frame, Sink, SinkError};
use volcano_core::{Phase, attrs};

use crate::run_log::{STATS_SCHEMA, TOPIC_PARTICLES, TOPIC_STATS, TOPIC_TRANSFORM, packed_points, point_cloud};

/// The live server could not start.
#[derive(Debug, Error)]
#[error("live view on {host}:{port}: {message}")]
pub struct LiveError {
    pub host: String,
    pub port: u16,
    pub message: String,
}

/// Whether `host` is a loopback address (`127.0.0.0/8`, `::1` or `localhost`): the only hosts `--live` binds to
/// without being told the address.
pub fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|a| a.is_loopback())
}

/// `HOST:PORT` (`[::1]:8765` for IPv6, a bare port for loopback) as host and port.
pub fn parse_address(s: &str) -> Result<(String, u16), String> {
    let bad = || format!("--live {s}: expected HOST:PORT (127.0.0.1:8765), [IPv6]:PORT or a port");
    let (host, port) = match s.rsplit_once(':') {
        Some((h, p)) if !h.is_empty() => (h.trim_start_matches('[').trim_end_matches(']'), p),
        Some(_) => return Err(bad()),
        None => ("127.0.0.1", s),
    };
    let port: u16 = port.parse().map_err(|_| bad())?;
    if host.is_empty() || host.contains(|c: char| c.is_whitespace() || c == '/') {
        return Err(bad());
    }
    Ok((host.to_string(), port))
}

/// Sets a flag when a viewer subscribes to the mountain's channel.
struct Resubscribed {
    topic: String,
    flag: Arc<AtomicBool>,
}

impl ServerListener for Resubscribed {
    fn on_subscribe(&self, _client: Client, channel: ChannelView) {
        if channel.topic() == self.topic {
            self.flag.store(true, Ordering::Relaxed);
        }
    }
}

/// The sink that serves the run to Foxglove (see the module doc).
pub struct LiveSink {
    server: Option<WebSocketServerHandle>,
    /// The SDK context of the channels and the server (which hold it only weakly).
    _context: Arc<Context>,
    particles: BTreeMap<Phase, Channel<PointCloud>>,
    transform: Channel<FrameTransform>,
    stats: Arc<RawChannel>,
    /// Every `stride`-th particle of each phase (`--snapshot-stride`).
    stride: usize,
    /// The mountain's last packed points (sent again only when they change or a viewer subscribes).
    last_boundary: Option<u64>,
    send_boundary: Arc<AtomicBool>,
    /// Phases sent so far: an empty phase is sent only once it had particles (as the log does).
    sent: std::collections::BTreeSet<Phase>,
    port: u16,
}

impl std::fmt::Debug for LiveSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LiveSink {{ port: {}, stride: {} }}", self.port, self.stride)
    }
}

impl LiveSink {
    /// Starts the server on `host:port` (port 0: any free port, see [`LiveSink::port`]) with its channels
    /// advertised, before the run's first frame, so a viewer can subscribe first.
    pub fn start(host: &str, port: u16, stride: usize) -> Result<LiveSink, LiveError> {
        let err = |message: String| LiveError { host: host.to_string(), port, message };
        let ctx = Context::new();
        let particles: BTreeMap<Phase, Channel<PointCloud>> = Phase::ALL
            .iter()
            .map(|&p| (p, ctx.channel_builder(format!("{TOPIC_PARTICLES}{}", p.name())).build::<PointCloud>()))
            .collect();
        let transform = ctx.channel_builder(TOPIC_TRANSFORM).build::<FrameTransform>();
        let stats = ctx
            .channel_builder(TOPIC_STATS)
            .message_encoding("json")
            .schema(Schema::new("volcano.SceneStats", "jsonschema", STATS_SCHEMA.as_bytes()))
            .build_raw()
            .map_err(|e| err(e.to_string()))?;
        let send_boundary = Arc::new(AtomicBool::new(false));
        let listener = Resubscribed {
            topic: format!("{TOPIC_PARTICLES}{}", Phase::Boundary.name()),
            flag: Arc::clone(&send_boundary),
        };
        let server = WebSocketServer::new()
            .name(concat!("volcano ", env!("CARGO_PKG_VERSION")))
            .bind(host, port)
            .context(&ctx)
            .listener(Arc::new(listener))
            .start_blocking()
            .map_err(|e| err(e.to_string()))?;
        let port = server.port();
        Ok(LiveSink {
            server: Some(server),
            _context: ctx,
            particles,
            transform,
            stats,
            stride: stride.max(1),
            last_boundary: None,
            send_boundary,
            sent: Default::default(),
            port,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    fn send(&mut self, p: &Pipeline, frame: &Frame) -> Result<(), SinkError> {
        let t = crate::run_log::ns(p.time_s());
        let mut tf = crate::run_log::scene_in_world();
        tf.timestamp = Some(foxglove::schemas::Timestamp::new(
            (t / 1_000_000_000).min(u64::from(u32::MAX)) as u32,
            (t % 1_000_000_000) as u32,
        ));
        self.transform.log_with_time(&tf, t);
        for (&phase, channel) in &self.particles {
            let store = p.store().phase(phase);
            if store.vec3(attrs::POSITION.name).is_err() || !channel.has_sinks() {
                continue;
            }
            if store.is_empty() && !self.sent.contains(&phase) {
                continue;
            }
            self.sent.insert(phase);
            let (fields, stride, data) = packed_points(store, self.stride);
            if phase == Phase::Boundary {
                let hash = crate::run_log::packed_hash(stride, &data);
                let asked = self.send_boundary.swap(false, Ordering::Relaxed);
                if self.last_boundary == Some(hash) && !asked {
                    continue;
                }
                self.last_boundary = Some(hash);
            }
            channel.log_with_time(&point_cloud(p.time_s(), fields, stride, data), t);
        }
        let mut v = serde_json::to_value(&frame.stats).map_err(|e| SinkError { source: Box::new(e) })?;
        v["frame"] = serde_json::json!(frame.index);
        self.stats.log_with_meta(v.to_string().as_bytes(), foxglove::PartialMetadata::with_log_time(t));
        Ok(())
    }
}

impl Sink for LiveSink {
    fn on_start(&mut self, _p: &Pipeline) -> Result<(), SinkError> {
        // A resumed run's mountain goes out with its first frame, as a fresh run's does.
        self.last_boundary = None;
        self.sent.clear();
        Ok(())
    }

    fn on_frame(&mut self, p: &Pipeline, frame: &mut Frame, _events: &mut Vec<Event>) -> Result<(), SinkError> {
        if frame.repeat {
            return Ok(());
        }
        self.send(p, frame)
    }

    fn close(&mut self) -> Result<(), SinkError> {
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_and_loopback_is_recognised() {
        assert_eq!(parse_address("127.0.0.1:8765"), Ok(("127.0.0.1".into(), 8765)));
        assert_eq!(parse_address("[::1]:9000"), Ok(("::1".into(), 9000)));
        assert_eq!(parse_address("8765"), Ok(("127.0.0.1".into(), 8765)));
        assert_eq!(parse_address("0.0.0.0:1"), Ok(("0.0.0.0".into(), 1)));
        for bad in ["", ":8765", "host:", "host:99999", "host:x", "a b:1", "http://x:1"] {
            assert!(parse_address(bad).is_err(), "{bad}");
        }
        assert!(is_loopback("127.0.0.1") && is_loopback("127.1.2.3") && is_loopback("::1") && is_loopback("localhost"));
        assert!(!is_loopback("0.0.0.0") && !is_loopback("192.168.1.2") && !is_loopback("example.org"));
    }
}

impl Drop for LiveSink {
    fn drop(&mut self) {
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
    }
}
