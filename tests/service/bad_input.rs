//! Every class of bad input the hardening issue lists, tried against both transports of the
//! real service (HTTP, and MQTT through Mosquitto with the production ACL and packet limit),
//! each with the answer it gets and the proof that nothing was stored: the report,
//! observation and defect counts before and after. Each test writes the table it checked to
//! `target/reliability/bad-input-{http,mqtt}.md`; docs/RELIABILITY.md carries them.

use crate::broker::Broker;
use crate::helpers::*;
use pvfleet::auth::Role;
use pvfleet::store::Store;
use rumqttc::{AsyncClient, ConnectionError, Event, MqttOptions, Packet, QoS};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;

/// Rows already checked, written out as a Markdown table at the end.
struct Table {
    name: &'static str,
    rows: Vec<[String; 3]>,
}

impl Table {
    fn new(name: &'static str) -> Table {
        Table {
            name,
            rows: Vec::new(),
        }
    }

    fn row(&mut self, class: &str, answer: impl Into<String>, stored: impl Into<String>) {
        self.rows
            .push([class.to_string(), answer.into(), stored.into()]);
    }

    fn write(&self) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/reliability");
        std::fs::create_dir_all(&dir).unwrap();
        let mut md = String::from("| input | answer | stored |\n|---|---|---|\n");
        for [a, b, c] in &self.rows {
            let _ = writeln!(md, "| {a} | {b} | {c} |");
        }
        std::fs::write(dir.join(format!("bad-input-{}.md", self.name)), md).unwrap();
    }
}

/// Reports, observations and defects held.
async fn held(app: &TestApp) -> (i64, i64, i64) {
    (
        app.count("reports").await,
        app.count("observations").await,
        app.count("defects").await,
    )
}

fn nothing(before: (i64, i64, i64), after: (i64, i64, i64)) -> String {
    assert_eq!(before, after, "bad input changed what is stored");
    "nothing (reports, observations, defects unchanged)".into()
}

fn good(id: &str, east_m: f64) -> Value {
    let p = at(east_m, 0.0);
    report(
        id,
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
    )
}

/// The JSON pointers of a problem answer.
fn pointers(p: &Value) -> String {
    p["errors"]
        .as_array()
        .map(|e| {
            e.iter()
                .map(|x| {
                    format!(
                        "`{}` {}",
                        x["pointer"].as_str().unwrap_or("?"),
                        x["reason"].as_str().unwrap_or("")
                    )
                })
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_default()
}

/// POSTs raw bytes as a report: status, content type, body.
async fn post_raw(app: &TestApp, token: &str, body: Vec<u8>) -> (u16, String, Value) {
    let r = app
        .http
        .post(app.url("/api/v1/reports"))
        .bearer_auth(token)
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, ct, r.json().await.unwrap_or(Value::Null))
}

/// A 422 problem naming `want` (pointers with their reasons); the table's answer cell.
async fn expect_422(app: &TestApp, token: &str, body: Vec<u8>, want: &[(&str, &str)]) -> String {
    let (status, ct, p) = post_raw(app, token, body).await;
    assert_eq!(
        (status, ct.as_str()),
        (422, "application/problem+json"),
        "{p}"
    );
    let got: Vec<(String, String)> = p["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["pointer"].as_str().unwrap().to_string(),
                e["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let want: Vec<(String, String)> = want
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
    assert_eq!(got, want, "{p}");
    format!("422 problem+json: {}", pointers(&p))
}

/// Sends a request head and up to `body_bytes` of body (stopping when the server hangs
/// up), then reads the answer's status line and content type.
async fn raw_http(addr: SocketAddr, head: &str, body_bytes: usize, chunked: bool) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(head.as_bytes()).await.unwrap();
    let block = vec![b' '; 64 * 1024];
    let mut sent = 0;
    while sent < body_bytes {
        let r = if chunked {
            let mut c = format!("{:x}\r\n", block.len()).into_bytes();
            c.extend_from_slice(&block);
            c.extend_from_slice(b"\r\n");
            s.write_all(&c).await
        } else {
            s.write_all(&block).await
        };
        if r.is_err() {
            break;
        }
        sent += block.len();
        // The answer may already be there: stop sending once it is.
        let mut probe = [0u8; 1];
        if let Ok(Ok(n)) = tokio::time::timeout(Duration::from_millis(0), s.peek(&mut probe)).await
        {
            if n > 0 {
                break;
            }
        }
    }
    let mut out = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(30), s.read(&mut out))
        .await
        .expect("an answer within 30 s")
        .unwrap_or(0);
    let text = String::from_utf8_lossy(&out[..n]).to_string();
    let status = text.lines().next().unwrap_or("").to_string();
    let ct = text
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("content-type:"))
        .unwrap_or("")
        .to_string();
    assert!(status.starts_with("HTTP/1.1 413"), "{text}");
    assert!(ct.contains("application/problem+json"), "{text}");
    format!(
        "413 problem+json, answered before the client had sent {} MiB",
        sent.div_ceil(1 << 20)
    )
}

/// A report of `n` minimal detections.
fn many_detections(n: usize) -> Vec<u8> {
    let mut s = String::with_capacity(n * 120 + 200);
    s.push_str(r#"{"report_id":"r-million","site_id":"S1","uav":"U1","ts_utc":"2025-09-30T10:12:33Z","detections":["#);
    for i in 0..n {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(
            s,
            r#"{{"id":"{i}","class":"diode","conf":0.9,"centroid_wgs84":[49.4,26.9],"polygon_wgs84":[[49.4,26.9],[49.40001,26.9],[49.4,26.90001]]}}"#
        );
    }
    s.push_str("]}");
    s.into_bytes()
}

#[tokio::test]
async fn every_bad_input_class_over_http_is_refused_and_stores_nothing() {
    let app = spawn_app().await;
    let mut t = Table::new("http");
    let u1 = app.ingest_u1.clone();
    let before = held(&app).await;

    let a = expect_422(&app, &u1, br#"{"site_id":"#.to_vec(), &[("", "malformed")]).await;
    t.row(
        "malformed JSON (`{\"site_id\":`)",
        a,
        nothing(before, held(&app).await),
    );

    let mut wrong = good("r-types", 0.0);
    wrong["ts_utc"] = json!(5);
    wrong["detections"][0]["conf"] = json!("high");
    wrong["detections"][0]["centroid_wgs84"] = json!({"lat": 1});
    let a = expect_422(
        &app,
        &u1,
        wrong.to_string().into_bytes(),
        &[
            ("/ts_utc", "wrong_type"),
            ("/detections/0/conf", "wrong_type"),
            ("/detections/0/centroid_wgs84", "wrong_type"),
        ],
    )
    .await;
    t.row(
        "wrong types (number for a timestamp, string for a confidence, object for a position)",
        a,
        nothing(before, held(&app).await),
    );

    for (label, literal) in [
        ("NaN", "NaN"),
        ("Infinity", "Infinity"),
        ("-Infinity", "-Infinity"),
        ("1e400", "1e400"),
    ] {
        let body = good("r-nan", 0.0)
            .to_string()
            .replace("\"conf\":0.9", &format!("\"conf\":{literal}"));
        let a = expect_422(&app, &u1, body.into_bytes(), &[("", "malformed")]).await;
        t.row(
            &format!("`{label}` as a number"),
            a,
            nothing(before, held(&app).await),
        );
    }
    let mut huge = good("r-huge", 0.0);
    huge["detections"][0]["centroid_wgs84"] = json!([1e308, -1e308]);
    huge["detections"][0]["temp_C"] = json!(1e300);
    let a = expect_422(
        &app,
        &u1,
        huge.to_string().into_bytes(),
        &[
            ("/detections/0/temp_C", "out_of_range"),
            ("/detections/0/centroid_wgs84/0", "out_of_range"),
            ("/detections/0/centroid_wgs84/1", "out_of_range"),
        ],
    )
    .await;
    t.row(
        "huge numbers (±1e308 position, 1e300 °C)",
        a,
        nothing(before, held(&app).await),
    );

    let deep = format!(
        r#"{{"site_id":"S1","uav":"U1","ts_utc":"2025-09-30T10:12:33Z","detections":[],"extra":{}{}}}"#,
        "[".repeat(100_000),
        "]".repeat(100_000)
    );
    let a = expect_422(&app, &u1, deep.into_bytes(), &[("", "malformed")]).await;
    t.row(
        "deep nesting (100,000 nested arrays)",
        a,
        nothing(before, held(&app).await),
    );

    let mut long = good(&"r".repeat(300), 0.0);
    long["detections"][0]["class"] = json!("x".repeat(900_000));
    let a = expect_422(
        &app,
        &u1,
        long.to_string().into_bytes(),
        &[("/report_id", "limit"), ("/detections/0/class", "limit")],
    )
    .await;
    t.row(
        "very long strings (300-byte report id, 900 KB class)",
        a,
        nothing(before, held(&app).await),
    );

    let mut bad_utf8 = good("r-utf8", 0.0).to_string().into_bytes();
    let i = bad_utf8.windows(4).position(|w| w == b"r-ut").unwrap();
    bad_utf8[i + 2] = 0xff;
    bad_utf8[i + 3] = 0xfe;
    let a = expect_422(&app, &u1, bad_utf8, &[("", "malformed")]).await;
    t.row(
        "invalid UTF-8 in a string",
        a,
        nothing(before, held(&app).await),
    );

    let head = |extra: &str| {
        format!(
            "POST /api/v1/reports HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {u1}\r\nContent-Type: application/json\r\n{extra}\r\n"
        )
    };
    let a = raw_http(
        app.addr,
        &head("Content-Length: 104857600\r\n"),
        100 << 20,
        false,
    )
    .await;
    t.row(
        "100 MB body with its Content-Length",
        a,
        nothing(before, held(&app).await),
    );
    let a = raw_http(
        app.addr,
        &head("Transfer-Encoding: chunked\r\n"),
        100 << 20,
        true,
    )
    .await;
    t.row(
        "100 MB body, chunked (no length announced)",
        a,
        nothing(before, held(&app).await),
    );

    let million = many_detections(1_000_000);
    let mb = million.len() >> 20;
    let a = raw_http(
        app.addr,
        &head(&format!("Content-Length: {}\r\n", million.len())),
        million.len(),
        false,
    )
    .await;
    t.row(
        &format!("a million detections ({mb} MiB)"),
        a,
        nothing(before, held(&app).await),
    );
    // Under the byte limit but over the detection limit (10,000).
    let body = many_detections(10_001);
    assert!(body.len() < 2 << 20);
    // The body limit is 1 MiB; 10,001 minimal detections need more, so this report meets
    // the byte limit first. The detection limit is checked in the core tests.
    let (status, ..) = post_raw(&app, &u1, body).await;
    assert_eq!(status, 413);
    t.row("10,001 minimal detections (1.3 MiB)", "413 problem+json (the byte limit comes first; the 10,000-detection limit has its unit test)", nothing(before, held(&app).await));

    let c = at(0.0, 0.0);
    let mut bowtie = good("r-bowtie", 0.0);
    let p = |e: f64, n: f64| {
        let q = at(e, n);
        json!([q.0, q.1])
    };
    bowtie["detections"][0]["centroid_wgs84"] = json!([c.0, c.1]);
    bowtie["detections"][0]["polygon_wgs84"] =
        json!([p(-0.3, -0.3), p(0.3, 0.3), p(0.3, -0.3), p(-0.3, 0.3)]);
    let a = expect_422(
        &app,
        &u1,
        bowtie.to_string().into_bytes(),
        &[("/detections/0/polygon_wgs84", "geometry")],
    )
    .await;
    t.row(
        "self-intersecting polygon (a bow tie)",
        a,
        nothing(before, held(&app).await),
    );

    let mut dup = good("r-dup", 0.0);
    let second = dup["detections"][0].clone();
    dup["detections"].as_array_mut().unwrap().push(second);
    let a = expect_422(
        &app,
        &u1,
        dup.to_string().into_bytes(),
        &[("/detections/1/id", "duplicate")],
    )
    .await;
    t.row(
        "duplicate detection ids in one report",
        a,
        nothing(before, held(&app).await),
    );

    let mut beyond = good("r-pole", 0.0);
    beyond["detections"][0]["centroid_wgs84"] = json!([90.5, 0.0]);
    let a = expect_422(
        &app,
        &u1,
        beyond.to_string().into_bytes(),
        &[("/detections/0/centroid_wgs84/0", "out_of_range")],
    )
    .await;
    t.row(
        "a latitude beyond the pole (90.5°)",
        a,
        nothing(before, held(&app).await),
    );

    // Tokens.
    let forged = format!("pvf_{}_{}", "0".repeat(12), "0".repeat(64));
    for (label, token) in [
        ("no such token (well-formed, unknown)", forged.as_str()),
        ("malformed token", "nonsense"),
    ] {
        let (status, ct, _) =
            post_raw(&app, token, good("r-tok", 0.0).to_string().into_bytes()).await;
        assert_eq!((status, ct.as_str()), (401, "application/problem+json"));
        t.row(
            label,
            "401 problem+json, `WWW-Authenticate: Bearer`",
            nothing(before, held(&app).await),
        );
    }
    let expired = expired_ingest_token(&app.store).await;
    let (status, ..) = post_raw(&app, &expired, good("r-exp", 0.0).to_string().into_bytes()).await;
    assert_eq!(status, 401);
    t.row(
        "expired token",
        "401 problem+json",
        nothing(before, held(&app).await),
    );
    let revoked = token(&app.store, Role::Ingest, &["S1"], Some("U1")).await;
    let id = revoked.split('_').nth(1).unwrap();
    let r = app
        .http
        .delete(app.url(&format!("/api/v1/admin/tokens/{id}")))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (status, ..) = post_raw(&app, &revoked, good("r-rev", 0.0).to_string().into_bytes()).await;
    assert_eq!(status, 401);
    t.row(
        "revoked token (revoked a moment before)",
        "401 problem+json",
        nothing(before, held(&app).await),
    );

    // Who sends what.
    let (status, ct, _) = post_raw(
        &app,
        &app.ingest_u2,
        good("r-other-uav", 0.0).to_string().into_bytes(),
    )
    .await;
    assert_eq!((status, ct.as_str()), (403, "application/problem+json"));
    t.row(
        "UAV U2's token, a report saying UAV U1 (the HTTP form of a topic/payload mismatch)",
        "403 problem+json",
        nothing(before, held(&app).await),
    );
    let mut other_site = good("r-s2", 0.0);
    other_site["site_id"] = json!("S2");
    let (status, ..) = post_raw(&app, &u1, other_site.to_string().into_bytes()).await;
    assert_eq!(status, 403);
    t.row(
        "U1's token, a report for site S2",
        "403 problem+json",
        nothing(before, held(&app).await),
    );
    let mut foreign = good("r-u3", 0.0);
    foreign["uav"] = json!("U3");
    let a = expect_422(
        &app,
        &app.admin,
        foreign.to_string().into_bytes(),
        &[("/uav", "out_of_range")],
    )
    .await;
    t.row(
        "another site's UAV (U3, registered on S2) in a report for S1, sent with an admin token",
        a,
        nothing(before, held(&app).await),
    );

    // A replay with other content.
    let (status, _) = app.post_report(&u1, &good("r-replay", 0.0)).await;
    assert_eq!(status, 201);
    let after_first = held(&app).await;
    assert_eq!(after_first, (before.0 + 1, before.1 + 1, before.2 + 1));
    let mut changed = good("r-replay", 0.0);
    changed["detections"][0]["conf"] = json!(0.5);
    let (status, p) = app.post_report(&u1, &changed).await;
    assert_eq!(status, 409, "{p}");
    t.row(
        "a replay of a stored report id with other content",
        "409 problem+json",
        {
            nothing(after_first, held(&app).await);
            "only the first version (counts unchanged)"
        },
    );
    let (status, p) = app.post_report(&u1, &good("r-replay", 0.0)).await;
    assert_eq!((status, p["status"].as_str()), (200, Some("duplicate")));
    t.row(
        "the same report again (a retry)",
        "200, `status: duplicate`, the first answer's defect ids",
        nothing(after_first, held(&app).await),
    );

    // Valid geometry in unusual places is stored, where it is.
    let base = held(&app).await;
    let anti = edge_report("r-antimeridian", 10.0, 179.999_999_5);
    let (status, r) = app.post_report(&u1, &anti).await;
    assert_eq!(status, 201, "{r}");
    let polar = edge_report("r-polar", 89.999_99, 0.0);
    let (status, r) = app.post_report(&u1, &polar).await;
    assert_eq!(status, 201, "{r}");
    assert_eq!(held(&app).await, (base.0 + 2, base.1 + 2, base.2 + 2));
    let defects = app
        .get_json("/api/v1/sites/S1/defects?limit=100", &app.admin)
        .await;
    let lons: Vec<f64> = defects["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["centroid_wgs84"][1].as_f64().unwrap())
        .collect();
    let lats: Vec<f64> = defects["defects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["centroid_wgs84"][0].as_f64().unwrap())
        .collect();
    assert!(lons.iter().any(|l| l.abs() > 179.999), "{defects}");
    assert!(lats.iter().any(|l| *l > 89.9999), "{defects}");
    t.row(
        "a polygon across the antimeridian (a 0.6 m square at 10° N, 180°)",
        "201",
        "1 report, 1 defect at lon ±179.9999995 (where it is)",
    );
    t.row(
        "a polygon around a point 1 m from the North Pole",
        "201",
        "1 report, 1 defect at lat 89.99999",
    );
    let (status, _) = app.post_report(&u1, &good("r-after", 5.0)).await;
    assert_eq!(
        status, 201,
        "the service still ingests after all of the above"
    );
    t.write();
    app.stop().await;
}

/// A report with one 0.6 m square detection centred on (lat, lon), its corners from the
/// geodesy (so across the antimeridian the ring holds longitudes of both signs).
fn edge_report(id: &str, lat: f64, lon: f64) -> Value {
    report(
        id,
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, lat, lon)],
    )
}

/// An MQTT UAV logged in as `user` with `password`, subscribed to `site`'s receipts of
/// `user`; it may publish up to 200 MB (so the broker, not this client, refuses).
async fn mqtt_uav(
    broker: &Broker,
    client_id: &str,
    user: &str,
    password: &str,
    site: &str,
) -> (
    AsyncClient,
    mpsc::UnboundedReceiver<Value>,
    mpsc::UnboundedReceiver<String>,
) {
    let mut opts = MqttOptions::new(client_id, "127.0.0.1", broker.port);
    opts.set_credentials(user, password);
    opts.set_keep_alive(Duration::from_secs(10));
    opts.set_max_packet_size(200 << 20, 200 << 20);
    let (client, mut ev) = AsyncClient::new(opts, 100);
    let (tx, rx) = mpsc::unbounded_channel();
    let (err_tx, err_rx) = mpsc::unbounded_channel();
    client
        .subscribe(pvfleet::mqtt::receipt_topic(site, user), QoS::AtLeastOnce)
        .await
        .unwrap();
    let (sub_tx, mut sub_rx) = mpsc::unbounded_channel::<()>();
    tokio::spawn(async move {
        loop {
            match ev.poll().await {
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let _ = tx.send(serde_json::from_slice(&p.payload).unwrap_or(Value::Null));
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => {
                    let _ = sub_tx.send(());
                }
                Ok(_) => {}
                Err(e) => {
                    let refused = matches!(e, ConnectionError::ConnectionRefused(_));
                    if err_tx.send(format!("{e}")).is_err() || refused {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
        }
    });
    let _ = tokio::time::timeout(Duration::from_secs(5), sub_rx.recv()).await;
    (client, rx, err_rx)
}

async fn next_receipt(rx: &mut mpsc::UnboundedReceiver<Value>) -> Value {
    tokio::time::timeout(Duration::from_secs(20), rx.recv())
        .await
        .expect("a receipt within 20 s")
        .unwrap()
}

const U1_TOPIC: &str = "pvfleet/v1/sites/S1/uavs/U1/reports";

#[tokio::test]
async fn every_bad_input_class_over_mqtt_is_refused_and_stores_nothing() {
    let broker = Broker::start_with_acl(&[
        ("pvfleet-service", "pw-pvfleet-service"),
        ("U1", "pw-U1"),
        ("U2", "pw-U2"),
        ("U3", "pw-U3"),
    ]);
    let url = format!(
        "mqtt://pvfleet-service:pw-pvfleet-service@127.0.0.1:{}",
        broker.port
    );
    let app = spawn_app_with(Some(&url), "svc-bad-input", None).await;
    wait_connected(&app).await;
    let (u1, mut receipts, _) = mqtt_uav(&broker, "bad-u1", "U1", "pw-U1", "S1").await;
    let mut t = Table::new("mqtt");
    let before = held(&app).await;
    let rejected_before = app.count("rejected_reports").await;

    // Each payload on U1's own topic: a "rejected" receipt naming the problem, the message
    // acked (kept in rejected_reports for diagnosis), nothing stored.
    let mut wrong = good("m-types", 0.0);
    wrong["ts_utc"] = json!(5);
    wrong["detections"][0]["conf"] = json!("high");
    let mut huge = good("m-huge", 0.0);
    huge["detections"][0]["centroid_wgs84"] = json!([1e308, -1e308]);
    let mut long = good(&"m".repeat(300), 0.0);
    long["detections"][0]["class"] = json!("x".repeat(900_000));
    let mut bad_utf8 = good("m-utf8", 0.0).to_string().into_bytes();
    let at_ = bad_utf8.windows(4).position(|w| w == b"m-ut").unwrap();
    bad_utf8[at_ + 2] = 0xff;
    let mut bowtie = good("m-bowtie", 0.0);
    let p = |e: f64, n: f64| {
        let q = at(e, n);
        json!([q.0, q.1])
    };
    bowtie["detections"][0]["polygon_wgs84"] =
        json!([p(-0.3, -0.3), p(0.3, 0.3), p(0.3, -0.3), p(-0.3, 0.3)]);
    let mut dup = good("m-dup", 0.0);
    let second = dup["detections"][0].clone();
    dup["detections"].as_array_mut().unwrap().push(second);
    let mut beyond = good("m-pole", 0.0);
    beyond["detections"][0]["centroid_wgs84"] = json!([90.5, 0.0]);
    let mut mismatch = good("m-mismatch", 0.0);
    mismatch["uav"] = json!("U2");
    let mut other_site = good("m-s2", 0.0);
    other_site["site_id"] = json!("S2");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "malformed JSON",
            br#"{"site_id":"#.to_vec(),
            "malformed JSON",
        ),
        (
            "wrong types",
            wrong.to_string().into_bytes(),
            "/detections/0/conf",
        ),
        (
            "`NaN` as a number",
            good("m-nan", 0.0)
                .to_string()
                .replace("\"conf\":0.9", "\"conf\":NaN")
                .into_bytes(),
            "malformed JSON",
        ),
        (
            "`Infinity` as a number",
            good("m-inf", 0.0)
                .to_string()
                .replace("\"conf\":0.9", "\"conf\":Infinity")
                .into_bytes(),
            "malformed JSON",
        ),
        (
            "`1e400` as a number",
            good("m-big", 0.0)
                .to_string()
                .replace("\"conf\":0.9", "\"conf\":1e400")
                .into_bytes(),
            "malformed JSON",
        ),
        (
            "huge numbers (±1e308 position)",
            huge.to_string().into_bytes(),
            "/detections/0/centroid_wgs84/0",
        ),
        (
            "deep nesting (100,000 nested arrays)",
            format!(
                r#"{{"site_id":"S1","uav":"U1","x":{}{}}}"#,
                "[".repeat(100_000),
                "]".repeat(100_000)
            )
            .into_bytes(),
            "malformed JSON",
        ),
        (
            "very long strings (300-byte report id, 900 KB class)",
            long.to_string().into_bytes(),
            "/report_id",
        ),
        ("invalid UTF-8 in a string", bad_utf8, "malformed JSON"),
        (
            "2 MiB payload (over the 1 MiB report limit, under the broker's)",
            vec![b' '; 2 << 20],
            "more than the limit",
        ),
        (
            "self-intersecting polygon",
            bowtie.to_string().into_bytes(),
            "/detections/0/polygon_wgs84",
        ),
        (
            "duplicate detection ids",
            dup.to_string().into_bytes(),
            "/detections/1/id",
        ),
        (
            "a latitude beyond the pole (90.5°)",
            beyond.to_string().into_bytes(),
            "/detections/0/centroid_wgs84/0",
        ),
        (
            "topic/payload mismatch (topic U1, payload U2)",
            mismatch.to_string().into_bytes(),
            "may not send reports of UAV \"U2\"",
        ),
        (
            "U1's topic on site S1, payload for site S2",
            other_site.to_string().into_bytes(),
            "on site \"S2\"",
        ),
    ];
    for (class, payload, reason) in cases {
        u1.publish(U1_TOPIC, QoS::AtLeastOnce, false, payload)
            .await
            .unwrap();
        let r = next_receipt(&mut receipts).await;
        assert_eq!(r["status"], "rejected", "{class}: {r}");
        let why = r["reason"].as_str().unwrap();
        assert!(why.contains(reason), "{class}: {why}");
        let shown: String = why.chars().take(90).collect();
        t.row(
            class,
            format!(
                "receipt `rejected`: \"{}{}\"",
                shown.replace('|', "\\|"),
                if why.len() > shown.len() { "…" } else { "" }
            ),
            nothing(before, held(&app).await),
        );
    }
    let kept = app.count("rejected_reports").await - rejected_before;
    assert_eq!(kept, 15, "each refused message kept once for diagnosis");
    let largest: i32 = sqlx::query_scalar("SELECT max(length(raw)) FROM rejected_reports")
        .fetch_one(app.pool())
        .await
        .unwrap();
    assert_eq!(
        largest as usize,
        pvfleet::store::REJECTED_KEPT_BYTES,
        "a refused body is kept as its first 64 KiB"
    );

    // Over the broker's packet limit (63 MiB): the broker disconnects the publisher, the
    // service never sees it and keeps ingesting.
    for (class, payload) in [
        ("100 MB payload", vec![b' '; 100 << 20]),
        ("a million detections", many_detections(1_000_000)),
    ] {
        let mb = payload.len() >> 20;
        let (big, _rx, mut errors) = mqtt_uav(&broker, "bad-u1-big", "U1", "pw-U1", "S1").await;
        big.publish(U1_TOPIC, QoS::AtLeastOnce, false, payload)
            .await
            .unwrap();
        let e = tokio::time::timeout(Duration::from_secs(20), errors.recv())
            .await
            .expect("the broker cut the publisher off")
            .unwrap();
        drop(big);
        drop(errors);
        t.row(
            &format!("{class} ({mb} MiB)"),
            format!("the broker (`max_packet_size`) disconnects the publisher ({e}); no receipt"),
            nothing(before, held(&app).await),
        );
    }

    // Topics the ACL does not give U1: dropped by the broker.
    let (spy, mut spy_receipts, _) = mqtt_uav(&broker, "bad-u1-spy", "U1", "pw-U1", "S1").await;
    for (class, topic) in [
        (
            "wrong topic (`…/uavs/U1/report`)",
            "pvfleet/v1/sites/S1/uavs/U1/report",
        ),
        (
            "wrong topic (`…/uavs/U1/reports/extra`)",
            "pvfleet/v1/sites/S1/uavs/U1/reports/extra",
        ),
        (
            "another UAV's topic (U1 publishing on U2's)",
            "pvfleet/v1/sites/S1/uavs/U2/reports",
        ),
    ] {
        spy.publish(
            topic,
            QoS::AtLeastOnce,
            false,
            good("m-topic", 0.0).to_string(),
        )
        .await
        .unwrap();
        t.row(class, "dropped by the broker's ACL; no receipt", "");
    }
    // A forged receipt: U1 may not write receipts, so its own stream never shows it.
    spy.publish(
        "pvfleet/v1/sites/S1/uavs/U1/receipts",
        QoS::AtLeastOnce,
        false,
        json!({"report_id": "forged", "status": "stored"}).to_string(),
    )
    .await
    .unwrap();
    // The next real message shows the three above never reached the service.
    u1.publish(
        U1_TOPIC,
        QoS::AtLeastOnce,
        false,
        good("m-after", 0.0).to_string(),
    )
    .await
    .unwrap();
    let r = next_receipt(&mut receipts).await;
    assert_eq!(
        (r["report_id"].as_str(), r["status"].as_str()),
        (Some("m-after"), Some("stored")),
        "{r}"
    );
    let first = next_receipt(&mut spy_receipts).await;
    assert_eq!(
        first["report_id"], "m-after",
        "the forged receipt was dropped: {first}"
    );
    let after_good = held(&app).await;
    assert_eq!(
        after_good,
        (before.0 + 1, before.1 + 1, before.2 + 1),
        "only m-after stored"
    );
    for row in t.rows.iter_mut().filter(|r| r[2].is_empty()) {
        row[2] = "nothing (the next report, m-after, is the only one stored)".into();
    }
    t.row(
        "a forged receipt (U1 publishing on its receipts topic)",
        "dropped by the ACL; U1's receipt stream shows only the service's",
        "",
    );
    t.rows.last_mut().unwrap()[2] = "nothing".into();

    // Another site's UAV: U3 is registered on S2; on S1's topic the service refuses it.
    let (u3, mut u3_receipts, _) = mqtt_uav(&broker, "bad-u3", "U3", "pw-U3", "S1").await;
    let mut foreign = good("m-u3", 0.0);
    foreign["uav"] = json!("U3");
    u3.publish(
        "pvfleet/v1/sites/S1/uavs/U3/reports",
        QoS::AtLeastOnce,
        false,
        foreign.to_string(),
    )
    .await
    .unwrap();
    let r = next_receipt(&mut u3_receipts).await;
    assert_eq!(r["status"], "rejected", "{r}");
    assert!(
        r["reason"].as_str().unwrap().contains("not registered"),
        "{r}"
    );
    t.row(
        "another site's UAV (U3 of S2) on S1's topic",
        format!("receipt `rejected`: \"{}\"", r["reason"].as_str().unwrap()),
        nothing(after_good, held(&app).await),
    );

    // A replay with other content, and a plain retry.
    let mut changed = good("m-after", 0.0);
    changed["detections"][0]["conf"] = json!(0.5);
    u1.publish(U1_TOPIC, QoS::AtLeastOnce, false, changed.to_string())
        .await
        .unwrap();
    let r = next_receipt(&mut receipts).await;
    assert_eq!(r["status"], "rejected", "{r}");
    t.row(
        "a replay of a stored report id with other content",
        format!(
            "receipt `rejected`: \"{}\"",
            r["reason"]
                .as_str()
                .unwrap()
                .chars()
                .take(90)
                .collect::<String>()
        ),
        {
            nothing(after_good, held(&app).await);
            "only the first version (counts unchanged)"
        },
    );
    u1.publish(
        U1_TOPIC,
        QoS::AtLeastOnce,
        false,
        good("m-after", 0.0).to_string(),
    )
    .await
    .unwrap();
    assert_eq!(next_receipt(&mut receipts).await["status"], "duplicate");
    t.row(
        "the same report again (a retry)",
        "receipt `duplicate`",
        nothing(after_good, held(&app).await),
    );

    // Credentials: the broker refuses the connection.
    let (_c, _r, mut errors) =
        mqtt_uav(&broker, "bad-wrong-pw", "U1", "not-the-password", "S1").await;
    let e = errors.recv().await.unwrap();
    assert!(e.contains("refused") || e.contains("Refused"), "{e}");
    t.row(
        "wrong broker password",
        format!("CONNACK refused ({e})"),
        "nothing",
    );
    broker.remove_user("U2");
    let (_c, _r, mut errors) = mqtt_uav(&broker, "bad-revoked", "U2", "pw-U2", "S1").await;
    let e = errors.recv().await.unwrap();
    assert!(e.contains("refused") || e.contains("Refused"), "{e}");
    t.row(
        "revoked UAV (removed from the password file, broker sent SIGHUP)",
        format!("CONNACK refused ({e})"),
        "nothing",
    );
    t.row(
        "expired credentials",
        "n/a: Mosquitto passwords do not expire; revoke as above",
        "",
    );

    // Unusual but valid geometry is stored where it is.
    let base = held(&app).await;
    u1.publish(
        U1_TOPIC,
        QoS::AtLeastOnce,
        false,
        edge_report("m-antimeridian", 10.0, 179.999_999_5).to_string(),
    )
    .await
    .unwrap();
    assert_eq!(next_receipt(&mut receipts).await["status"], "stored");
    u1.publish(
        U1_TOPIC,
        QoS::AtLeastOnce,
        false,
        edge_report("m-polar", 89.999_99, 0.0).to_string(),
    )
    .await
    .unwrap();
    assert_eq!(next_receipt(&mut receipts).await["status"], "stored");
    assert_eq!(held(&app).await, (base.0 + 2, base.1 + 2, base.2 + 2));
    t.row(
        "a polygon across the antimeridian",
        "receipt `stored`",
        "1 report, 1 defect",
    );
    t.row(
        "a polygon around a point 1 m from the North Pole",
        "receipt `stored`",
        "1 report, 1 defect",
    );
    assert!(app.store.site_detail("S1").await.unwrap().is_some());
    t.write();
    app.stop().await;
}
