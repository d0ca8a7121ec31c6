//! The service embedded without its `main` (as a benchmark or a tool builds it): building
//! it installs the TLS crypto provider its HTTP clients need. Found by the ingest benchmark:
//! without one, the webhook worker panicked when it built its client, and webhooks were
//! silently dead. Its own test binary, so no other test has installed the provider first.

use pvfleet::config::{Config, Layer};
use pvfleet::startup::Application;

#[tokio::test]
async fn building_the_service_installs_the_crypto_provider() {
    assert!(
        rustls::crypto::CryptoProvider::get_default().is_none(),
        "nothing installed it before"
    );
    let dir = std::env::temp_dir().join(format!("pvfleet-embedded-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = Config::resolve(Layer {
        database_url: Some(format!("sqlite://{}/e.db", dir.display())),
        listen: Some("127.0.0.1:0".parse().unwrap()),
        mqtt_embedded_listen: Some("off".into()),
        ..Default::default()
    })
    .unwrap();
    let app = Application::build(config).await.unwrap();
    assert!(rustls::crypto::CryptoProvider::get_default().is_some());
    // And a webhook client builds (it panicked here before).
    reqwest::Client::builder().build().unwrap();
    drop(app);
    let _ = std::fs::remove_dir_all(&dir);
}
