//! TLS for real: the HTTPS listener with a private CA (reqwest, curl and the onboard
//! publisher), client certificates for UAVs, a SIGHUP reload of a renewed certificate with
//! a connection open, the service's broker link over mqtts:// to Mosquitto, and the start
//! refusing bad certificate files with one line naming them. Certificates are made by the
//! product's own `deploy/make-certs.sh` (openssl).

use crate::broker::Broker;
use crate::helpers::*;
use pvfleet::config::{Config, Layer};
use pvfleet::tls::{MqttTls, ServerTlsFiles};
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::publish::{drain_http, HttpTls};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Runs `deploy/make-certs.sh` into `dir` (for 127.0.0.1 and localhost, valid 2 days).
pub fn make_certs(dir: &Path, clients: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/make-certs.sh");
    let mut cmd = Command::new("bash");
    cmd.arg(script)
        .arg(dir)
        .args(["--days", "2", "--host", "127.0.0.1", "--host", "localhost"]);
    for c in clients {
        cmd.args(["--client", c]);
    }
    let out = cmd.output().expect("bash runs");
    assert!(
        out.status.success(),
        "make-certs.sh: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn files(dir: &Path, client_ca: bool) -> ServerTlsFiles {
    ServerTlsFiles {
        cert_file: dir.join("server.pem"),
        key_file: dir.join("server.key"),
        client_ca_file: client_ca.then(|| dir.join("ca.pem")),
    }
}

async fn https_app(tls: ServerTlsFiles) -> TestApp {
    spawn_app_tuned(Backend::Postgis, move |c| c.https = Some(tls)).await
}

fn https_url(app: &TestApp, path: &str) -> String {
    format!("https://127.0.0.1:{}{path}", app.addr.port())
}

/// A client trusting only the CA in `dir`.
fn trusting(dir: &Path) -> reqwest::Client {
    trusting_as(dir, None)
}

/// A client trusting only the CA in `dir`, presenting the client certificate `name` made
/// there (`client-NAME.pem` and `.key`) when given.
fn trusting_as(dir: &Path, name: Option<&str>) -> reqwest::Client {
    let pem = std::fs::read(dir.join("ca.pem")).unwrap();
    let mut b = reqwest::Client::builder()
        .tls_certs_only(reqwest::Certificate::from_pem_bundle(&pem).unwrap());
    if let Some(n) = name {
        let identity = [
            std::fs::read(dir.join(format!("client-{n}.pem"))).unwrap(),
            std::fs::read(dir.join(format!("client-{n}.key"))).unwrap(),
        ]
        .concat();
        b = b.identity(reqwest::Identity::from_pem(&identity).unwrap());
    }
    b.build().unwrap()
}

// Multi-threaded: curl runs as a blocking child process while the service answers it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_serves_clients_that_trust_its_ca_and_nobody_over_plain_http() {
    let dir = tempfile::tempdir().unwrap();
    make_certs(dir.path(), &[]);
    let app = https_app(files(dir.path(), false)).await;
    let client = trusting(dir.path());
    let r = client
        .get(https_url(&app, "/healthz"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["strict-transport-security"],
        "max-age=31536000; includeSubDomains"
    );
    let r = client
        .post(https_url(&app, "/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .json(&u1_report("tls-1", 0.0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    // The system's roots do not know the private CA; plain HTTP gets no answer at all.
    let e = reqwest::Client::new()
        .get(https_url(&app, "/healthz"))
        .send()
        .await
        .unwrap_err();
    assert!(e.is_connect(), "{e:?}");
    assert!(reqwest::Client::new()
        .get(format!("http://{}/healthz", app.addr))
        .send()
        .await
        .is_err());
    // curl, as an operator would check it.
    let curl = |extra: &[&str]| {
        Command::new("curl")
            .args(["-sS", "-o", "/dev/null", "-w", "%{http_code}"])
            .args(extra)
            .arg(https_url(&app, "/healthz"))
            .output()
            .expect("curl runs")
    };
    let ca = dir.path().join("ca.pem");
    let ok = curl(&["--cacert", ca.to_str().unwrap()]);
    assert_eq!(String::from_utf8_lossy(&ok.stdout), "200", "{ok:?}");
    let refused = curl(&[]);
    assert_eq!(refused.status.code(), Some(60), "{refused:?}");
    // The onboard publisher: without the CA nothing is sent, with it everything is stored.
    let outbox_dir = tempfile::tempdir().unwrap();
    let mut outbox = Outbox::open(outbox_dir.path(), OutboxLimits::default()).unwrap();
    for i in 0..3 {
        let r = u1_report(&format!("tls-outbox-{i}"), 5.0 + 4.0 * i as f64);
        outbox.push(r.to_string().as_bytes()).unwrap();
    }
    let base = https_url(&app, "");
    let s = drain_http(
        &mut outbox,
        &base,
        &app.ingest_u1,
        &HttpTls::default(),
        Duration::from_millis(700),
    )
    .await
    .unwrap();
    assert_eq!((s.stored, s.left), (0, 3), "{s:?}");
    let tls = HttpTls {
        ca_pem: Some(std::fs::read(&ca).unwrap()),
        identity_pem: None,
    };
    let s = drain_http(
        &mut outbox,
        &base,
        &app.ingest_u1,
        &tls,
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    assert_eq!((s.stored, s.left), (3, 0), "{s:?}");
    assert_eq!(app.count("reports").await, 4);
    // The container healthcheck (`pvfleet healthcheck`, the image has no curl).
    let healthcheck = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_pvfleet"))
            .args(["healthcheck", "--url", &https_url(&app, "")])
            .args(extra)
            .output()
            .unwrap()
    };
    let ok = healthcheck(&["--ca-file", ca.to_str().unwrap()]);
    assert!(ok.status.success(), "{ok:?}");
    assert!(String::from_utf8_lossy(&ok.stdout).contains("\"ready\""));
    let untrusted = healthcheck(&[]);
    assert_eq!(untrusted.status.code(), Some(1), "{untrusted:?}");
    let line = String::from_utf8_lossy(&untrusted.stderr);
    assert!(line.contains("no answer from https://127.0.0.1:"), "{line}");
    app.stop().await;
}

#[tokio::test]
async fn with_a_client_ca_reports_need_a_uav_certificate_and_reading_does_not() {
    let dir = tempfile::tempdir().unwrap();
    make_certs(dir.path(), &["U1"]);
    let app = https_app(files(dir.path(), true)).await;
    let plain = trusting(dir.path());
    let with_cert = trusting_as(dir.path(), Some("U1"));
    // A dashboard without a certificate reads.
    let r = plain
        .get(https_url(&app, "/api/v1/sites"))
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // A token alone no longer sends reports.
    let r = plain
        .post(https_url(&app, "/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .json(&u1_report("cc-1", 0.0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: serde_json::Value = r.json().await.unwrap();
    assert!(
        p["detail"].as_str().unwrap().contains("client certificate"),
        "{p}"
    );
    assert_eq!(app.count("reports").await, 0);
    let r = with_cert
        .post(https_url(&app, "/api/v1/reports"))
        .bearer_auth(&app.ingest_u1)
        .json(&u1_report("cc-1", 0.0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    // The certificate does not replace the token.
    let r = with_cert
        .post(https_url(&app, "/api/v1/reports"))
        .json(&u1_report("cc-2", 4.0))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    app.stop().await;
}

fn copy_pair(from: &Path, to: &Path) {
    for f in ["server.pem", "server.key"] {
        std::fs::copy(from.join(f), to.join(f)).unwrap();
    }
}

fn sighup() {
    let ok = Command::new("kill")
        .args(["-HUP", &std::process::id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

#[tokio::test]
async fn sighup_reloads_a_renewed_certificate_and_keeps_open_connections() {
    let (old, new, live) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    // Two CAs: a client trusting only one of them tells which certificate is served.
    make_certs(old.path(), &[]);
    make_certs(new.path(), &[]);
    copy_pair(old.path(), live.path());
    let app = https_app(files(live.path(), false)).await;
    let (old_client, new_client) = (trusting(old.path()), trusting(new.path()));
    let get = |c: &reqwest::Client| c.get(https_url(&app, "/healthz")).send();
    assert_eq!(get(&old_client).await.unwrap().status(), 200);
    assert!(get(&new_client).await.is_err());
    // Renew in place and signal.
    copy_pair(new.path(), live.path());
    sighup();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while get(&trusting(new.path())).await.is_err() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the renewed certificate was not served"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The connection opened before the reload still answers (a new one with the old CA
    // would fail: the old certificate is gone).
    assert_eq!(get(&old_client).await.unwrap().status(), 200);
    assert!(get(&trusting(old.path())).await.is_err());
    // A broken renewal is refused and the certificate in use stays.
    std::fs::write(live.path().join("server.pem"), "not a certificate").unwrap();
    sighup();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(get(&trusting(new.path())).await.unwrap().status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn the_service_reads_its_broker_over_mqtts_with_a_private_ca() {
    let (broker, tls_port, ca) = Broker::start_with_tls();
    let dir = tempfile::tempdir().unwrap();
    let ca_file = dir.path().join("broker-ca.pem");
    std::fs::write(&ca_file, &ca).unwrap();
    let settings = |ca: &Path, id: &str| {
        let mut m = pvfleet::mqtt::MqttSettings::from_url(
            &format!("mqtts://127.0.0.1:{tls_port}"),
            id.into(),
            None,
        )
        .unwrap();
        m.tls = Some(MqttTls::load(Some(ca), None, None).unwrap());
        m
    };
    let m = settings(&ca_file, "svc-mqtts");
    let app = spawn_app_tuned(Backend::Postgis, move |c| c.mqtt = Some(m)).await;
    wait_connected(&app).await;
    // A UAV publishes on the broker's plain listener; the service reads it over TLS.
    let mut opts = rumqttc::MqttOptions::new("uav-mqtts", "127.0.0.1", broker.port);
    opts.set_keep_alive(Duration::from_secs(10));
    let (client, mut ev) = rumqttc::AsyncClient::new(opts, 10);
    tokio::spawn(async move { while ev.poll().await.is_ok() {} });
    client
        .publish(
            "pvfleet/v1/sites/S1/uavs/U1/reports",
            rumqttc::QoS::AtLeastOnce,
            false,
            u1_report("mqtts-1", 0.0).to_string(),
        )
        .await
        .unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
    while app.count("reports").await < 1 {
        assert!(tokio::time::Instant::now() < deadline, "not stored");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    app.stop().await;
    // Trusting another CA, the service never connects (and says why in its log).
    let other = tempfile::tempdir().unwrap();
    make_certs(other.path(), &[]);
    let m = settings(&other.path().join("ca.pem"), "svc-mqtts-wrong");
    let wrong = spawn_app_tuned(Backend::Postgis, move |c| c.mqtt = Some(m)).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let ready = wrong.readiness().await;
    assert_eq!(ready["broker"], "down", "{ready}");
    wrong.stop().await;
}

/// The configuration of a service with these TLS keys (no database is touched).
fn resolve(tweak: impl FnOnce(&mut Layer)) -> Result<Config, String> {
    let mut layer = Layer {
        database_url: Some("postgres://unused".into()),
        ..Default::default()
    };
    tweak(&mut layer);
    Config::resolve(layer).map_err(|e| e.to_string())
}

#[test]
fn bad_certificate_files_stop_the_start_with_one_line_naming_them() {
    let dir = tempfile::tempdir().unwrap();
    let other = tempfile::tempdir().unwrap();
    make_certs(dir.path(), &["svc"]);
    make_certs(other.path(), &[]);
    let d = |f: &str| dir.path().join(f);
    let good = resolve(|l| {
        l.tls_cert_file = Some(d("server.pem"));
        l.tls_key_file = Some(d("server.key"));
    })
    .unwrap();
    assert!(good.https.is_some());
    // Another certificate's key.
    let e = resolve(|l| {
        l.tls_cert_file = Some(d("server.pem"));
        l.tls_key_file = Some(other.path().join("server.key"));
    })
    .unwrap_err();
    assert!(e.starts_with("tls_key_file: "), "{e}");
    assert!(e.contains("does not fit the certificate"), "{e}");
    assert!(!e.contains('\n'), "{e}");
    // A missing file; half a pair.
    let e = resolve(|l| {
        l.tls_cert_file = Some(d("absent.pem"));
        l.tls_key_file = Some(d("server.key"));
    })
    .unwrap_err();
    assert!(
        e.starts_with("tls_cert_file: ") && e.contains("absent.pem"),
        "{e}"
    );
    let e = resolve(|l| l.tls_cert_file = Some(d("server.pem"))).unwrap_err();
    assert_eq!(e, "tls_key_file: is needed with tls_cert_file");
    // An expired certificate (signed by the same CA, valid until yesterday).
    let expired = expired_cert(dir.path());
    let e = resolve(|l| {
        l.tls_cert_file = Some(expired.clone());
        l.tls_key_file = Some(d("server.key"));
    })
    .unwrap_err();
    assert!(e.contains("the certificate expired on"), "{e}");
    // The broker link: its CA, a client pair that does not fit, TLS files for mqtt://.
    let ok = resolve(|l| {
        l.mqtt_url = Some("mqtts://broker.example:8883".into());
        l.mqtt_ca_file = Some(d("ca.pem"));
        l.mqtt_client_cert_file = Some(d("client-svc.pem"));
        l.mqtt_client_key_file = Some(d("client-svc.key"));
    })
    .unwrap();
    assert_eq!(ok.mqtt.unwrap().port, 8883);
    let e = resolve(|l| {
        l.mqtt_url = Some("mqtts://broker.example".into());
        l.mqtt_client_cert_file = Some(d("client-svc.pem"));
        l.mqtt_client_key_file = Some(d("server.key"));
    })
    .unwrap_err();
    assert!(e.starts_with("mqtt_client_key_file: "), "{e}");
    let e = resolve(|l| {
        l.mqtt_url = Some("mqtts://broker.example".into());
        l.mqtt_ca_file = Some(expired.clone());
    })
    .unwrap_err();
    assert!(
        e.starts_with("mqtt_ca_file: ") && e.contains("expired"),
        "{e}"
    );
    let e = resolve(|l| {
        l.mqtt_url = Some("mqtt://broker.example".into());
        l.mqtt_ca_file = Some(d("ca.pem"));
    })
    .unwrap_err();
    assert_eq!(
        e,
        "mqtt_ca_file: is for an mqtts:// broker, and mqtt_url is mqtt://"
    );
}

/// A certificate for 127.0.0.1 signed by the CA in `dir` with the server key, valid until
/// yesterday.
fn expired_cert(dir: &Path) -> PathBuf {
    let run = |args: &[&str]| {
        let out = Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(&[
        "req",
        "-new",
        "-key",
        "server.key",
        "-subj",
        "/CN=127.0.0.1",
        "-out",
        "old.csr",
    ]);
    run(&[
        "x509",
        "-req",
        "-in",
        "old.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-days",
        "-1",
        "-out",
        "expired.pem",
    ]);
    dir.join("expired.pem")
}

#[test]
fn secrets_come_from_files_and_other_tools_variables_are_left_alone() {
    let dir = tempfile::tempdir().unwrap();
    let url_file = dir.path().join("database_url");
    std::fs::write(&url_file, "postgres://pvfleet:s3cret@db:5432/pvfleet\n").unwrap();
    let pw_file = dir.path().join("mqtt_password");
    std::fs::write(&pw_file, "broker-pw\n").unwrap();
    let env = Layer::from_env(
        [
            ("PVFLEET_DATABASE_URL_FILE", url_file.to_str().unwrap()),
            ("PVFLEET_MQTT_URL", "mqtt://pvfleet-service@mqtt:1883"),
            ("PVFLEET_MQTT_PASSWORD_FILE", pw_file.to_str().unwrap()),
            // What pvdetect, simulate and the compose file read: not the service's.
            ("PVFLEET_TOKEN", "pvf_x"),
            ("PVFLEET_DB_PASSWORD", "s3cret"),
            ("PVFLEET_MQTT_PASSWORD", "broker-pw"),
        ]
        .map(|(a, b)| (a.to_string(), b.to_string())),
    )
    .unwrap();
    let c = Config::resolve(env).unwrap();
    assert_eq!(c.database_url, "postgres://pvfleet:s3cret@db:5432/pvfleet");
    assert_eq!(
        c.mqtt.unwrap().credentials,
        Some(("pvfleet-service".into(), "broker-pw".into()))
    );
    let e = resolve(|l| l.database_url_file = Some(url_file.clone())).unwrap_err();
    assert_eq!(
        e,
        "database_url_file: is set together with database_url: set one of them"
    );
    std::fs::write(&url_file, "\n").unwrap();
    let e = Config::resolve(Layer {
        database_url_file: Some(url_file.clone()),
        ..Default::default()
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.starts_with("database_url_file: ") && e.ends_with("is empty"),
        "{e}"
    );
}
