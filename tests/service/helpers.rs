//! Spawning the real service against the private PostgreSQL that `scripts/test` started:
//! a fresh database per test, the real `Application::build`, port 0.

use pvfleet::admin::{create_token, TokenRequest};
use pvfleet::auth::Role;
use pvfleet::config::{Config, Layer};
use pvfleet::startup::Application;
use pvfleet::store::{AnyStore, Store};
use serde_json::{json, Value};
use sqlx::Connection;
use std::net::SocketAddr;

/// The server URL `scripts/test` exports; a test without it fails, never skips.
pub fn server_url() -> String {
    std::env::var("PVTEST_DATABASE_URL").expect(
        "PVTEST_DATABASE_URL is not set: run the tests through scripts/test, which starts a private PostGIS",
    )
}

/// Creates an empty database with a unique name and returns its URL.
pub async fn fresh_database() -> String {
    let server = server_url();
    let mut bytes = [0u8; 6];
    getrandom::fill(&mut bytes).unwrap();
    let name = format!(
        "pvtest_{}",
        bytes.iter().map(|b| format!("{b:02x}")).collect::<String>()
    );
    let mut conn = sqlx::PgConnection::connect(&server)
        .await
        .expect("the test server answers");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&mut conn)
        .await
        .unwrap();
    let (base, _) = server.rsplit_once('/').unwrap();
    format!("{base}/{name}")
}

/// A running service with a site, two UAVs and tokens.
pub struct TestApp {
    pub addr: SocketAddr,
    pub database_url: String,
    pub store: AnyStore,
    pub http: reqwest::Client,
    pub admin: String,
    /// Ingest token of UAV "U1" on site "S1".
    pub ingest_u1: String,
    /// Ingest token of UAV "U2" on site "S1".
    pub ingest_u2: String,
    pub stop: Option<tokio::sync::oneshot::Sender<()>>,
    pub task: Option<tokio::task::JoinHandle<()>>,
}

/// MQTT settings of a test service: broker URL, client id, shared group.
pub type MqttArgs<'a> = Option<(&'a str, &'a str, Option<&'a str>)>;

pub fn config(database_url: &str, mqtt: MqttArgs<'_>) -> Config {
    Config::resolve(Layer {
        database_url: Some(database_url.to_string()),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        mqtt_url: mqtt.map(|m| m.0.to_string()),
        mqtt_client_id: mqtt.map(|m| m.1.to_string()),
        mqtt_shared_group: mqtt.and_then(|m| m.2.map(String::from)),
        shutdown_grace_s: Some(5),
        mqtt_embedded_listen: Some("off".into()),
        // Tests and benches drive hundreds of requests a second from one address; the
        // limits have their own test.
        rate_limit_per_ip: Some(0),
        rate_limit_per_token: Some(0),
        ..Default::default()
    })
    .unwrap()
}

type Running = (
    SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
);

/// Starts an Application on `database_url`; returns its address, stop sender and task.
pub async fn start(database_url: &str) -> Running {
    start_with(database_url, None).await
}

/// [`start`] with MQTT ingest.
pub async fn start_with(database_url: &str, mqtt: MqttArgs<'_>) -> Running {
    start_configured(config(database_url, mqtt)).await
}

/// Starts an Application with this configuration.
pub async fn start_configured(config: Config) -> Running {
    let app = Application::build(config)
        .await
        .expect("the service starts");
    let addr = app.addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        app.run_until(async move {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    (addr, tx, task)
}

pub async fn token(store: &impl Store, role: Role, sites: &[&str], uav: Option<&str>) -> String {
    create_token(
        store,
        &TokenRequest {
            role,
            sites: sites.iter().map(|s| s.to_string()).collect(),
            uav: uav.map(String::from),
            label: Some("test".into()),
            expires_in_days: None,
        },
    )
    .await
    .unwrap()
    .token
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with(None, "", None).await
}

/// A fresh database with sites S1 (UAVs U1, U2) and S2 (U3), and a service on it; with MQTT
/// ingest when `mqtt_url` is given.
pub async fn spawn_app_with(
    mqtt_url: Option<&str>,
    client_id: &str,
    shared: Option<&str>,
) -> TestApp {
    spawn_app_on(Backend::Postgis, mqtt_url, client_id, shared).await
}

/// Which store a test service runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// A fresh database on the private PostGIS.
    Postgis,
    /// A fresh SQLite file in a temporary directory.
    Sqlite,
}

/// A fresh, empty database of `backend`: its URL.
pub async fn fresh_store(backend: Backend) -> String {
    match backend {
        Backend::Postgis => fresh_database().await,
        Backend::Sqlite => {
            let dir = tempfile::tempdir().unwrap().keep();
            format!("sqlite://{}/pvfleet.db", dir.display())
        }
    }
}

/// [`spawn_app_with`] on either backend.
pub async fn spawn_app_on(
    backend: Backend,
    mqtt_url: Option<&str>,
    client_id: &str,
    shared: Option<&str>,
) -> TestApp {
    pvfleet::telemetry::init(pvfleet::config::LogFormat::Human, "warn");
    pvfleet::install_tls_provider();
    let database_url = fresh_store(backend).await;
    let store = AnyStore::connect(&database_url, 2, std::time::Duration::from_secs(5))
        .await
        .unwrap();
    store.migrate().await.unwrap();
    pvfleet::admin::create_site(&store, "S1", Some("Plant one"), None, None)
        .await
        .unwrap();
    pvfleet::admin::create_site(&store, "S2", Some("Plant two"), None, None)
        .await
        .unwrap();
    for u in ["U1", "U2"] {
        pvfleet::admin::register_uav(&store, "S1", u, Some("M300 RTK + H20T"))
            .await
            .unwrap();
    }
    pvfleet::admin::register_uav(&store, "S2", "U3", None)
        .await
        .unwrap();
    app_on(
        database_url,
        store,
        mqtt_url.map(|u| (u, client_id, shared)),
    )
    .await
}

/// Another service on an existing test database (a restart, or a second replica).
pub async fn restart_app(database_url: &str, mqtt_url: Option<&str>, client_id: &str) -> TestApp {
    restart_app_shared(database_url, mqtt_url, client_id, None).await
}

/// [`restart_app`] in a shared-subscription group.
pub async fn restart_app_shared(
    database_url: &str,
    mqtt_url: Option<&str>,
    client_id: &str,
    shared: Option<&str>,
) -> TestApp {
    let store = AnyStore::connect(database_url, 2, std::time::Duration::from_secs(5))
        .await
        .unwrap();
    app_on(
        database_url.to_string(),
        store,
        mqtt_url.map(|u| (u, client_id, shared)),
    )
    .await
}

async fn app_on(database_url: String, store: AnyStore, mqtt: MqttArgs<'_>) -> TestApp {
    app_configured(database_url, store, config_of(mqtt)).await
}

/// The test configuration of a database, with MQTT settings.
fn config_of(mqtt: MqttArgs<'_>) -> impl FnOnce(&str) -> Config + '_ {
    move |url| config(url, mqtt)
}

/// [`spawn_app_on`] (no MQTT) with the configuration changed by `tweak` first.
pub async fn spawn_app_tuned(backend: Backend, tweak: impl FnOnce(&mut Config)) -> TestApp {
    let app = spawn_app_on(backend, None, "", None).await;
    let (database_url, store) = (app.database_url.clone(), app.store.clone());
    app.stop().await;
    app_configured(database_url, store, move |url| {
        let mut c = config(url, None);
        tweak(&mut c);
        c
    })
    .await
}

/// [`restart_app`] (no MQTT) with the configuration changed by `tweak` first.
pub async fn restart_app_tuned(database_url: &str, tweak: impl FnOnce(&mut Config)) -> TestApp {
    let store = AnyStore::connect(database_url, 2, std::time::Duration::from_secs(5))
        .await
        .unwrap();
    app_configured(database_url.to_string(), store, move |url| {
        let mut c = config(url, None);
        tweak(&mut c);
        c
    })
    .await
}

async fn app_configured(
    database_url: String,
    store: AnyStore,
    config: impl FnOnce(&str) -> Config,
) -> TestApp {
    let (addr, stop, task) = start_configured(config(&database_url)).await;
    let admin = token(&store, Role::Admin, &[], None).await;
    let ingest_u1 = token(&store, Role::Ingest, &["S1"], Some("U1")).await;
    let ingest_u2 = token(&store, Role::Ingest, &["S1"], Some("U2")).await;
    TestApp {
        addr,
        database_url,
        store,
        http: reqwest::Client::new(),
        admin,
        ingest_u1,
        ingest_u2,
        stop: Some(stop),
        task: Some(task),
    }
}

/// Waits until the service reports its broker connection up.
pub async fn wait_connected(app: &TestApp) {
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(15);
    loop {
        let r = app.readiness().await;
        if r["broker"] == "up" {
            return;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the service did not connect to the broker: {r}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

impl TestApp {
    /// The `/readyz` answer (whatever its status).
    pub async fn readiness(&self) -> Value {
        self.http
            .get(self.url("/readyz"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    /// The `/metrics` exposition.
    pub async fn metrics(&self) -> String {
        self.http
            .get(self.url("/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// Switches a site to one defect per DBSCAN cluster (no statistical split), for tests
    /// about DBSCAN's own behaviour (chains, bridges, ε).
    pub async fn without_split(&self, site: &str) {
        let r = self
            .post(
                &format!("/api/v1/admin/sites/{site}/recluster"),
                &self.admin,
                serde_json::json!({"split": "none"}).to_string(),
            )
            .await;
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }

    /// The PostgreSQL pool of a PostGIS test service, for tests that inspect rows.
    pub fn pool(&self) -> &sqlx::PgPool {
        self.store
            .postgis_pool()
            .expect("this test inspects PostGIS rows")
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// POSTs `body` to `path` with a bearer token (no content type: admin calls).
    pub async fn post(&self, path: &str, token: &str, body: String) -> reqwest::Response {
        self.http
            .post(self.url(path))
            .bearer_auth(token)
            .body(body)
            .send()
            .await
            .unwrap()
    }

    /// GETs `path` with a bearer token: the status and the body as text.
    pub async fn get(&self, path: &str, token: &str) -> (u16, String) {
        let r = self
            .http
            .get(self.url(path))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.text().await.unwrap())
    }

    /// GETs JSON; panics on anything but 200.
    pub async fn get_json(&self, path: &str, token: &str) -> Value {
        let (status, text) = self.get(path, token).await;
        assert_eq!(status, 200, "GET {path}: {text}");
        serde_json::from_str(&text).unwrap()
    }

    /// PATCHes JSON: the status and the body.
    pub async fn patch(&self, path: &str, token: &str, body: Value) -> (u16, Value) {
        let r = self
            .http
            .patch(self.url(path))
            .bearer_auth(token)
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
    }

    pub async fn post_report(&self, token: &str, body: &Value) -> (u16, Value) {
        let r = self
            .http
            .post(self.url("/api/v1/reports"))
            .bearer_auth(token)
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    pub async fn count(&self, table: &str) -> i64 {
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT count(*) FROM {table}")))
            .fetch_one(self.pool())
            .await
            .unwrap()
    }

    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.task.take() {
            t.await.unwrap();
        }
    }
}

/// A square detection polygon of half-size `half_m` around (lat, lon).
pub fn detection(id: &str, class: &str, conf: f64, lat: f64, lon: f64) -> Value {
    use pvfleet_core::geodesy::{destination, LatLon};
    let c = LatLon::new(lat, lon);
    let ring: Vec<[f64; 2]> = [45.0, 135.0, 225.0, 315.0]
        .iter()
        .map(|b| destination(c, *b, 0.3 * std::f64::consts::SQRT_2))
        .map(|p| [p.lat_deg, p.lon_deg])
        .collect();
    json!({"id": id, "class": class, "conf": conf, "temp_C": 70.0,
           "centroid_wgs84": [lat, lon], "polygon_wgs84": ring,
           "media": {"rgb": format!("gs://b/{id}.jpg")}})
}

/// A report of UAV `uav` on site `site` with the given detections.
pub fn report(report_id: &str, site: &str, uav: &str, detections: Vec<Value>) -> Value {
    json!({"report_id": report_id, "site_id": site, "uav": uav, "flight_id": format!("{uav}-f1"),
           "ts_utc": "2025-09-30T10:12:33Z", "detections": detections})
}

/// A point `east_m` metres east and `north_m` north of the test plant's origin.
/// A report of UAV U1 on site S1 with one single-cell hot spot `east_m` metres east of the
/// test origin ([`at`]).
/// U1's report `r-row` on S1 of `n` detections 5 m apart in a row, alternating
/// hotspot_single (CoA 2) and junction_box_heat (CoA 3): `n` defects.
pub fn row_report(n: usize) -> Value {
    let dets: Vec<Value> = (0..n)
        .map(|i| {
            let p = at(5.0 * i as f64, 0.5);
            let class = if i % 2 == 0 {
                "hotspot_single"
            } else {
                "junction_box_heat"
            };
            detection(&format!("d{i}"), class, 0.9, p.0, p.1)
        })
        .collect();
    report("r-row", "S1", "U1", dets)
}

pub fn u1_report(report_id: &str, east_m: f64) -> Value {
    let p = at(east_m, 0.0);
    report(
        report_id,
        "S1",
        "U1",
        vec![detection("d1", "hotspot_single", 0.9, p.0, p.1)],
    )
}

pub fn at(east_m: f64, north_m: f64) -> (f64, f64) {
    use pvfleet_core::geodesy::{destination, LatLon};
    let p = destination(
        destination(LatLon::new(49.407251, 26.984173), 90.0, east_m),
        0.0,
        north_m,
    );
    (p.lat_deg, p.lon_deg)
}

/// Runs `cmd` in bash with `scripts/lib/services.sh` sourced, `PGDIR` set to `pgdir` and
/// `PG_EXTRA_OPTS` to `pg_extra_opts` (for tests that run a PostgreSQL of their own);
/// panics on failure, returns what it printed.
pub fn services_sh(pgdir: &std::path::Path, pg_extra_opts: &str, cmd: &str) -> String {
    let out = std::process::Command::new("bash")
        .arg("-c")
        .arg(format!("source scripts/lib/services.sh && {cmd}"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("PGDIR", pgdir)
        .env("PG_EXTRA_OPTS", pg_extra_opts)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{cmd}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// An ingest token of UAV "U1" on site "S1" that expired a second ago.
pub async fn expired_ingest_token(store: &impl Store) -> String {
    let t = pvfleet::auth::generate().unwrap();
    store
        .insert_token(&pvfleet::store::TokenRow {
            token_id: &t.token_id,
            secret_hash: &t.secret_hash,
            role: Role::Ingest,
            uav_id: Some("U1"),
            site_ids: &["S1".to_string()],
            label: None,
            expires_at: Some(chrono::Utc::now() - chrono::Duration::seconds(1)),
        })
        .await
        .unwrap();
    t.token
}

/// A store answer as the JSON the API serves.
pub fn json_of<T: serde::Serialize>(answer: T) -> serde_json::Value {
    serde_json::to_value(answer).expect("a store answer serialises")
}

/// A module layout of `n` modules 2 m wide in a row along the test plant's origin.
pub fn layout_geojson(n: usize) -> Value {
    let features: Vec<Value> = (0..n)
        .map(|i| {
            let x = i as f64 * 2.0 - 1.0;
            let ring: Vec<[f64; 2]> = [
                (x, -1.0),
                (x + 1.9, -1.0),
                (x + 1.9, 1.0),
                (x, 1.0),
                (x, -1.0),
            ]
            .iter()
            .map(|&(e, n)| {
                let (lat, lon) = at(e, n);
                [lon, lat]
            })
            .collect();
            json!({"type": "Feature", "properties": {"module_id": format!("M{i}")},
                   "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    json!({"type": "FeatureCollection", "features": features})
}

/// Runs one SQL statement on the test store, whichever it is (literal SQL: test values).
pub async fn exec(store: &AnyStore, sql: &str) {
    match store {
        AnyStore::Postgis(s) => {
            sqlx::query(sqlx::AssertSqlSafe(sql.to_string()))
                .execute(s.pool())
                .await
                .unwrap_or_else(|e| panic!("{sql}: {e}"));
        }
        AnyStore::Sqlite(s) => {
            sqlx::query(sqlx::AssertSqlSafe(sql.to_string()))
                .execute(s.pool())
                .await
                .unwrap_or_else(|e| panic!("{sql}: {e}"));
        }
    }
}

/// The value of an unlabelled metric in a `/metrics` page.
pub fn metric(page: &str, name: &str) -> f64 {
    page.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .unwrap_or_else(|| panic!("no {name}"))
        .trim()
        .parse()
        .unwrap()
}

/// Holds site S1's consolidation lock, as another replica's transaction would: taken
/// before the reports are sent (else the first could slip through), let go by
/// [`release_when_waiting`].
pub async fn hold_site(app: &TestApp) -> sqlx::Transaction<'static, sqlx::Postgres> {
    let mut blocker = app.pool().begin().await.unwrap();
    sqlx::query("SELECT pg_advisory_xact_lock(hashtextextended('pvfleet/site/S1', 0))")
        .execute(&mut *blocker)
        .await
        .unwrap();
    blocker
}

/// Lets [`hold_site`]'s lock go once the service has `n` reports waiting for it.
pub async fn release_when_waiting(
    app: &TestApp,
    blocker: sqlx::Transaction<'static, sqlx::Postgres>,
    n: f64,
) {
    let mut tries = 0;
    loop {
        let waiting = metric(&app.metrics().await, "pvfleet_ingest_waiting_reports");
        if waiting >= n {
            break;
        }
        tries += 1;
        assert!(tries < 600, "only {waiting} of {n} reports ever waited");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    blocker.rollback().await.unwrap();
}
