//! Flags end to end: a ledger with a `flag` record (written by `eds ledger append`), pushed by
//! `eds push` to an `eds-cloud serve` whose flag fan-out goes to the shared Mosquitto and to a
//! FIFO queue of moto's SQS. An external `mosquitto_sub` receives the event on
//! `eds/flags/{device}`, and an SQS receive gets it too; both carry the record hash.

use std::time::Duration;

use eds_tests::ingest::*;
use serde_json::{json, Value};

const DEVICE: &str = "flag-rig-1";

/// Receives (and deletes) the queue's messages until at least one arrived or `secs` passed;
/// each as `{"body": <json>, "record_hash": <message attribute>}`.
fn sqs_receive(queue_url: &str, secs: u64) -> Vec<Value> {
    let out = python(
        r#"
import sys, json, time, boto3
sqs = boto3.client("sqs", endpoint_url=sys.argv[1], region_name="us-east-1")
url, deadline, got = sys.argv[2], time.time() + float(sys.argv[3]), []
while time.time() < deadline:
    r = sqs.receive_message(QueueUrl=url, MaxNumberOfMessages=10, WaitTimeSeconds=1,
                            MessageAttributeNames=["All"], AttributeNames=["All"])
    for m in r.get("Messages", []):
        attr = m.get("MessageAttributes", {}).get("record_hash", {}).get("StringValue")
        got.append({"body": json.loads(m["Body"]), "record_hash": attr,
                    "group_id": m.get("Attributes", {}).get("MessageGroupId")})
        sqs.delete_message(QueueUrl=url, ReceiptHandle=m["ReceiptHandle"])
    if got:
        break
print(json.dumps(got))
"#,
        &[&services().moto_url, queue_url, &secs.to_string()],
    );
    serde_json::from_str(out.trim()).expect("the receive script prints JSON")
}

#[test]
fn a_pushed_flag_reaches_mqtt_and_sqs_with_its_record_hash() {
    let s = services();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");
    let payload = dir.join("flag.json");
    let location = json!({"x_m": 12.25, "y_m": -3.5, "z_m": 1.75, "zone": "B2"});
    std::fs::write(
        &payload,
        json!({"deviation_mm": 31.5, "class": "dent", "location": location}).to_string(),
    )
    .unwrap();
    append(&db, &key, DEVICE, "mission_start", &[], None);
    let flag_hash = append(&db, &key, DEVICE, "flag", &[], Some(&payload));
    append(&db, &key, DEVICE, "mission_end", &[], None);

    let queue_url = create_fifo_queue("eds-e2e-flags");
    let flags = format!(
        "[flags]\nretry_interval_secs = 1\n\n[flags.mqtt]\nhost = {:?}\nport = {}\nclient_id = {:?}\n\n[flags.sqs]\nqueue_url = {queue_url:?}\nendpoint = {:?}\nregion = \"us-east-1\"\n",
        s.mqtt_host,
        s.mqtt_port,
        unique_name("eds-e2e-cloud"),
        s.moto_url
    );
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(DEVICE, &pubkey)],
        &flags,
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let topic = format!("eds/flags/{DEVICE}");
    let sub = Subscriber::start(&s.mqtt_host, s.mqtt_port, &topic, 1);

    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}\n{}", cloud.log());
    assert_eq!(p.json["records_stored"], 3, "{}", p.json);

    let expected = |v: &Value| {
        assert_eq!(v["device_id"], DEVICE, "{v}");
        assert_eq!(v["sequence"], 1, "{v}");
        assert_eq!(v["deviation_mm"], 31.5, "{v}");
        assert_eq!(v["class"], "dent", "{v}");
        assert_eq!(v["location"], location, "{v}");
        assert_eq!(v["record_hash"], flag_hash.as_str(), "{v}");
        assert!(v["timestamp_ms"].as_u64().is_some(), "{v}");
    };

    let (_, got_topic, event) = sub
        .messages(1, Duration::from_secs(20))
        .pop()
        .expect("one message");
    assert_eq!(got_topic, topic);
    expected(&event);

    let messages = sqs_receive(&queue_url, 20);
    assert_eq!(messages.len(), 1, "{messages:?}\n{}", cloud.log());
    let m = &messages[0];
    expected(&m["body"]);
    assert_eq!(m["record_hash"], flag_hash.as_str(), "{m}");
    assert_eq!(m["group_id"], DEVICE, "{m}");

    // Pushing again publishes nothing new (the record is not stored again).
    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}");
    assert!(sqs_receive(&queue_url, 3).is_empty());
}
