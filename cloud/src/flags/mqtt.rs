//! MQTT sink (`rumqttc`): QoS 1 publishes to `eds/flags/{device_id}`, acknowledged by the
//! broker's PUBACK.
//!
//! A background task owns the rumqttc [`EventLoop`] and polls it forever: when the connection
//! drops, `poll` errors, the task fails every waiting publish (retriable), waits with a capped,
//! jittered backoff and polls again, which reconnects. Publishes are correlated with their
//! PUBACK by packet id: rumqttc handles requests one at a time in channel order, emitting
//! exactly one `Outgoing::Publish(pkid)` per publish request (a packet-id collision only
//! delays it and holds back later requests), so a FIFO of waiters, pushed under the same lock
//! that sends the request, is popped in the same order. After a connection error the task,
//! under that lock, drains what is left in the request channel and resets the session state
//! (the session is clean: the broker has none to resume), so the FIFO and the channel start
//! empty together and nothing is published after its waiter was told it failed without that
//! waiter being gone.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use async_trait::async_trait;
use rumqttc::{AsyncClient, Event, EventLoop, MqttOptions, MqttState, Outgoing, Packet, QoS};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;

use super::{FlagEvent, FlagSink, SinkError};
use crate::config::MqttConfig;

/// How long `publish` waits for the PUBACK by default.
pub const DEFAULT_ACK_TIMEOUT: Duration = Duration::from_secs(10);
/// Topic prefix; the device id follows.
pub const TOPIC_PREFIX: &str = "eds/flags/";

const KEEP_ALIVE: Duration = Duration::from_secs(15);
const MIN_BACKOFF: Duration = Duration::from_millis(200);
const MAX_BACKOFF: Duration = Duration::from_secs(5);
const REQUEST_CAPACITY: usize = 256;
const INFLIGHT: u16 = 100;
/// Flag payloads carry device-written JSON of up to 64 KiB; leave room for it (rumqttc's
/// default of 10 KiB would turn a large flag into a connection error on every retry).
const MAX_PACKET: usize = 256 * 1024;

type Waiter = oneshot::Sender<Result<(), SinkError>>;

#[derive(Debug, Default)]
struct Tracking {
    connected: bool,
    /// Publish requests in rumqttc's channel, in order, not yet given a packet id.
    queued: VecDeque<Waiter>,
    /// Publishes written to the broker, by packet id, waiting for the PUBACK.
    inflight: HashMap<u16, Waiter>,
    last_error: Option<String>,
}

#[derive(Debug)]
struct Shared {
    tracking: Mutex<Tracking>,
    connected: watch::Sender<bool>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Tracking> {
        self.tracking.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Publishes flag events to an MQTT broker with QoS 1.
pub struct MqttSink {
    client: AsyncClient,
    shared: Arc<Shared>,
    ack_timeout: Duration,
    broker: String,
    task: JoinHandle<()>,
}

impl std::fmt::Debug for MqttSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MqttSink")
            .field("broker", &self.broker)
            .field("connected", &self.is_connected())
            .field("ack_timeout", &self.ack_timeout)
            .finish()
    }
}

impl MqttSink {
    /// Starts the connection task (inside a Tokio runtime) with [`DEFAULT_ACK_TIMEOUT`]. It
    /// connects in the background: until it has, `publish` fails with
    /// [`SinkError::NotConnected`]; see [`MqttSink::wait_connected`].
    ///
    /// With `tls_ca` it connects over TLS (and presents `client_cert` when set); with
    /// `username` it authenticates with the password of `password_file`. The error names the
    /// setting whose file is unusable.
    pub fn new(config: &MqttConfig) -> Result<MqttSink, String> {
        Self::with_ack_timeout(config, DEFAULT_ACK_TIMEOUT)
    }

    /// Like [`MqttSink::new`] with another PUBACK timeout.
    pub fn with_ack_timeout(
        config: &MqttConfig,
        ack_timeout: Duration,
    ) -> Result<MqttSink, String> {
        let mut options = MqttOptions::new(&config.client_id, &config.host, config.port);
        options
            .set_keep_alive(KEEP_ALIVE)
            .set_clean_session(true)
            .set_inflight(INFLIGHT)
            .set_max_packet_size(MAX_PACKET, MAX_PACKET);
        match (&config.tls_ca, &config.client_cert) {
            (Some(ca), _) => {
                let tls = eds_shared::tls::client_config(
                    &eds_shared::tls::ClientTls {
                        ca_file: Some(ca.clone()),
                        client_cert: config.client_cert.clone(),
                        client_key: config.client_key.clone(),
                    },
                    rustls::RootCertStore::empty,
                )
                .map_err(|e| format!("TLS (tls_ca, client_cert, client_key): {e}"))?;
                options.set_transport(rumqttc::Transport::tls_with_config(
                    rumqttc::TlsConfiguration::Rustls(tls),
                ));
            }
            (None, Some(_)) => return Err("client_cert needs tls_ca".into()),
            (None, None) if config.client_key.is_some() => {
                return Err("client_key needs tls_ca and client_cert".into())
            }
            (None, None) => {}
        }
        match (&config.username, &config.password_file) {
            (Some(user), Some(file)) => {
                let text = std::fs::read_to_string(file)
                    .map_err(|e| format!("password_file {}: {e}", file.display()))?;
                let password = text.lines().next().unwrap_or("").trim_end();
                if password.is_empty() {
                    return Err(format!(
                        "password_file {}: expected the password on its first line",
                        file.display()
                    ));
                }
                options.set_credentials(user, password);
            }
            (Some(user), None) => {
                options.set_credentials(user, "");
            }
            (None, Some(_)) => return Err("password_file needs username".into()),
            (None, None) => {}
        }
        let (client, eventloop) = AsyncClient::new(options, REQUEST_CAPACITY);
        let (connected, _) = watch::channel(false);
        let shared = Arc::new(Shared {
            tracking: Mutex::new(Tracking::default()),
            connected,
        });
        let broker = format!("{}:{}", config.host, config.port);
        let task = tokio::spawn(drive(eventloop, shared.clone(), broker.clone()));
        Ok(MqttSink {
            client,
            shared,
            ack_timeout,
            broker,
            task,
        })
    }

    /// Whether the sink has a connection to the broker right now.
    pub fn is_connected(&self) -> bool {
        self.shared.lock().connected
    }

    /// Waits until connected, at most `timeout`; returns whether it is.
    pub async fn wait_connected(&self, timeout: Duration) -> bool {
        let mut rx = self.shared.connected.subscribe();
        tokio::time::timeout(timeout, rx.wait_for(|c| *c))
            .await
            .is_ok_and(|r| r.is_ok())
    }

    /// `host:port` of the broker.
    pub fn broker(&self) -> &str {
        &self.broker
    }
}

impl Drop for MqttSink {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// The topic of a device's flags, `None` when the device id could put MQTT wildcards or
/// levels in it (ids of stored records never do).
pub fn topic(device_id: &str) -> Option<String> {
    eds_proto::DeviceId::new(device_id).ok()?;
    Some(format!("{TOPIC_PREFIX}{device_id}"))
}

#[async_trait]
impl FlagSink for MqttSink {
    fn name(&self) -> &'static str {
        "mqtt"
    }

    async fn publish(&self, e: &FlagEvent) -> Result<(), SinkError> {
        let topic = topic(&e.device_id)
            .ok_or_else(|| SinkError::Rejected(format!("device id {:?}", e.device_id)))?;
        let payload = e.to_json();
        let ack = {
            let mut t = self.shared.lock();
            if !t.connected {
                let why = t.last_error.clone().unwrap_or_else(|| "connecting".into());
                return Err(SinkError::NotConnected(format!("{}: {why}", self.broker)));
            }
            self.client
                .try_publish(topic, QoS::AtLeastOnce, false, payload)
                .map_err(|e| SinkError::Transport(format!("{}: {e}", self.broker)))?;
            let (tx, rx) = oneshot::channel();
            t.queued.push_back(tx);
            rx
        };
        match tokio::time::timeout(self.ack_timeout, ack).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(SinkError::NotConnected(format!(
                "{}: connection lost before the acknowledgement",
                self.broker
            ))),
            Err(_) => Err(SinkError::Timeout(self.ack_timeout)),
        }
    }
}

fn fail_all(t: &mut Tracking, why: &str) {
    for w in t.queued.drain(..).chain(t.inflight.drain().map(|(_, w)| w)) {
        let _ = w.send(Err(SinkError::NotConnected(why.to_owned())));
    }
}

/// Polls the event loop forever, correlating PUBACKs and reconnecting with backoff.
async fn drive(mut eventloop: EventLoop, shared: Arc<Shared>, broker: String) {
    let mut backoff = MIN_BACKOFF;
    let mut failures: u64 = 0;
    loop {
        match eventloop.poll().await {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                {
                    let mut t = shared.lock();
                    t.connected = true;
                    t.last_error = None;
                }
                shared.connected.send_replace(true);
                if failures > 0 {
                    tracing::info!(broker, failures, "mqtt: reconnected");
                } else {
                    tracing::info!(broker, "mqtt: connected");
                }
                backoff = MIN_BACKOFF;
                failures = 0;
            }
            Ok(Event::Outgoing(Outgoing::Publish(pkid))) => {
                let mut t = shared.lock();
                if let Some(w) = t.queued.pop_front() {
                    if let Some(old) = t.inflight.insert(pkid, w) {
                        let _ = old.send(Err(SinkError::Transport(format!(
                            "packet id {pkid} reused before its acknowledgement"
                        ))));
                    }
                }
            }
            Ok(Event::Incoming(Packet::PubAck(ack))) => {
                if let Some(w) = shared.lock().inflight.remove(&ack.pkid) {
                    let _ = w.send(Ok(()));
                }
            }
            Ok(_) => {}
            Err(e) => {
                let why = format!("{broker}: {e}");
                {
                    let mut t = shared.lock();
                    let was_connected = t.connected;
                    t.connected = false;
                    fail_all(&mut t, &why);
                    // Drop whatever is still in the request channel (its waiters were just
                    // failed) and start the next session with empty state.
                    eventloop.clean();
                    eventloop.pending.clear();
                    eventloop.state = MqttState::new(eventloop.mqtt_options.inflight(), false);
                    t.last_error = Some(e.to_string());
                    if was_connected {
                        tracing::warn!(broker, error = %e, "mqtt: connection lost");
                    } else if failures == 0 {
                        tracing::warn!(broker, error = %e, "mqtt: cannot connect");
                    } else {
                        tracing::debug!(broker, error = %e, failures, "mqtt: cannot connect");
                    }
                }
                shared.connected.send_replace(false);
                failures += 1;
                tokio::time::sleep(super::outbox::jitter(backoff, 0.5)).await;
                backoff = (backoff * 2).min(MAX_BACKOFF);
            }
        }
    }
}
