//! The O&M console: a one-page web app (the repository's `console/` folder, embedded in the
//! binary when it is built) served under `/console/`, with `/` sending there.
//!
//! Its assets are served under `/console/assets/{hash}/…`, where the hash is of every
//! asset's path and bytes: a new build changes every URL, so the assets are cached for a
//! year (`immutable`) while the page itself (`/console/`) is revalidated every time. The
//! page loads nothing from elsewhere (Leaflet is vendored in `console/vendor/`), and its
//! Content-Security-Policy says so: scripts and styles from this origin only, no inline
//! script, requests to this origin only; images may come from the web (a sighting's
//! thumbnail, a site's basemap tiles).

use axum::extract::Path;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use sha2::{Digest, Sha256};
use std::sync::LazyLock;

/// One embedded file of `console/`.
struct Asset {
    path: &'static str,
    bytes: &'static [u8],
    content_type: &'static str,
}

macro_rules! asset {
    ($path:literal, $type:expr) => {
        Asset {
            path: $path,
            bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/console/", $path)),
            content_type: $type,
        }
    };
}

const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";
const PNG: &str = "image/png";

/// Every file the page may load.
const ASSETS: &[Asset] = &[
    asset!("app.js", JS),
    asset!("api.js", JS),
    asset!("ui.js", JS),
    asset!("layers.js", JS),
    asset!("sites.js", JS),
    asset!("site.js", JS),
    asset!("defect.js", JS),
    asset!("alarms.js", JS),
    asset!("inspections.js", JS),
    asset!("console.css", CSS),
    asset!("icon.svg", "image/svg+xml"),
    asset!("vendor/leaflet/leaflet.js", JS),
    asset!("vendor/leaflet/leaflet.css", CSS),
    asset!("vendor/leaflet/images/layers.png", PNG),
    asset!("vendor/leaflet/images/layers-2x.png", PNG),
    asset!("vendor/leaflet/images/marker-icon.png", PNG),
    asset!("vendor/leaflet/images/marker-icon-2x.png", PNG),
    asset!("vendor/leaflet/images/marker-shadow.png", PNG),
    asset!("vendor/leaflet/LICENSE", "text/plain; charset=utf-8"),
];

const INDEX: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/console/index.html"));

/// The console's Content-Security-Policy.
pub const CSP_CONSOLE: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob: https: http:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'";

/// The assets' hash and the page that names it.
struct Bundle {
    hash: String,
    index: String,
}

static BUNDLE: LazyLock<Bundle> = LazyLock::new(|| {
    let mut h = Sha256::new();
    for a in ASSETS {
        h.update(a.path.as_bytes());
        h.update([0]);
        h.update((a.bytes.len() as u64).to_le_bytes());
        h.update(a.bytes);
    }
    let hash: String = h.finalize()[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let index = INDEX.replace("{{ASSETS}}", &format!("/console/assets/{hash}"));
    Bundle { hash, index }
});

/// The path prefix of this build's assets (`/console/assets/{hash}`).
pub fn assets_prefix() -> String {
    format!("/console/assets/{}", BUNDLE.hash)
}

fn with_headers(
    status: StatusCode,
    content_type: &'static str,
    cache: &'static str,
    body: impl IntoResponse,
) -> Response {
    let mut r = (status, body).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP_CONSOLE),
    );
    r
}

/// The console's routes: `/` and `/console` send to `/console/`, the page, its assets.
pub fn router<S: Clone + Send + Sync + 'static>() -> axum::Router<S> {
    use axum::routing::get;
    axum::Router::new()
        .route("/", get(root))
        .route("/console", get(root))
        .route("/console/", get(index))
        .route(
            "/console/assets/{hash}/{*path}",
            get(asset).layer(tower_http::compression::CompressionLayer::new()),
        )
}

/// `GET /`: the console.
pub async fn root() -> Redirect {
    Redirect::permanent("/console/")
}

/// `GET /console/`: the page (revalidated on every visit: it names this build's assets).
pub async fn index() -> Response {
    with_headers(
        StatusCode::OK,
        "text/html; charset=utf-8",
        "no-cache",
        BUNDLE.index.clone(),
    )
}

/// `GET /console/assets/{hash}/{*path}`: an asset, cached for good when `hash` is this
/// build's. An older page asking with its own hash (open across an upgrade) gets this
/// build's file uncached rather than a broken page.
pub async fn asset(Path((hash, path)): Path<(String, String)>) -> Response {
    let Some(a) = ASSETS.iter().find(|a| a.path == path) else {
        return super::error::ApiError::NotFound(format!("no console asset {path:?}"))
            .into_response();
    };
    let cache = if hash == BUNDLE.hash {
        "public, max-age=31536000, immutable"
    } else {
        "no-store"
    };
    with_headers(StatusCode::OK, a.content_type, cache, a.bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The page loads every asset through the hashed prefix, and nothing inline (the CSP
    /// refuses inline scripts; one would fail in the browser, silently to a test of the
    /// server alone).
    #[test]
    fn the_page_names_its_assets_by_hash_and_has_no_inline_script() {
        let page = &BUNDLE.index;
        assert!(!page.contains("{{ASSETS}}"));
        let prefix = assets_prefix();
        for src in page.split("src=\"").skip(1) {
            let url = &src[..src.find('"').unwrap()];
            let path = url.strip_prefix(&format!("{prefix}/")).unwrap_or_else(|| {
                panic!("{url} is not one of this build's assets");
            });
            assert!(ASSETS.iter().any(|a| a.path == path), "{path}");
        }
        for tag in page.split("<script").skip(1) {
            let head = &tag[..tag.find('>').unwrap()];
            assert!(head.contains("src="), "an inline script: <script{head}>");
        }
        for (i, _) in page.match_indices(" on") {
            let name: String = page[i + 3..]
                .chars()
                .take_while(char::is_ascii_alphabetic)
                .collect();
            assert!(
                !page[i + 3 + name.len()..].starts_with('='),
                "an inline event handler: on{name}"
            );
        }
    }

    /// Every module the app imports is served.
    #[test]
    fn every_imported_module_is_an_asset() {
        for a in ASSETS.iter().filter(|a| a.path.ends_with(".js")) {
            let text = std::str::from_utf8(a.bytes).unwrap();
            for line in text.lines().filter(|l| l.starts_with("import ")) {
                let Some(from) = line.split("from '").nth(1) else {
                    continue;
                };
                let module = from.split('\'').next().unwrap();
                let module = module.strip_prefix("./").unwrap_or(module);
                if module == "node:fs" {
                    continue;
                }
                assert!(
                    ASSETS.iter().any(|x| x.path == module),
                    "{} imports {module}, which is not served",
                    a.path
                );
            }
        }
    }
}
