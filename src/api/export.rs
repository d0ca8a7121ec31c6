//! Exports of a site's defects: GeoJSON (RFC 7946), KML 2.2 and CSV, with the list's
//! filters, streamed from the database in constant memory: rows are written one at a time
//! into a small buffer that is handed to the response body whenever it passes 64 KiB. A
//! database failure mid-stream aborts the body (the client sees a truncated transfer, never
//! a silently short but well-formed file).

use super::error::ApiError;
use super::{principal_or_query_token, take_param, Reader};
use crate::state::AppState;
use crate::store::DefectQuery;
use crate::store::{Store, StoreError};
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use pvfleet_core::export::csv::CsvWriter;
use pvfleet_core::export::geojson::GeoJsonWriter;
use pvfleet_core::export::kml::KmlDocWriter;
use pvfleet_core::export::kmz::KmzWriter;
use pvfleet_core::merge::DefectSummary;
use std::io;

/// Bytes buffered before they go to the client.
const CHUNK: usize = 64 * 1024;

/// An export format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// RFC 7946 FeatureCollection.
    GeoJson,
    /// KML 2.2 document.
    Kml,
    /// The KML document zipped as `doc.kml` (KMZ).
    Kmz,
    /// RFC 4180 CSV.
    Csv,
}

impl Format {
    fn content_type(self) -> &'static str {
        match self {
            Format::GeoJson => "application/geo+json",
            Format::Kml => "application/vnd.google-earth.kml+xml",
            Format::Kmz => "application/vnd.google-earth.kmz",
            Format::Csv => "text/csv; charset=utf-8; header=present",
        }
    }

    fn extension(self) -> &'static str {
        match self {
            Format::GeoJson => "geojson",
            Format::Kml => "kml",
            Format::Kmz => "kmz",
            Format::Csv => "csv",
        }
    }
}

enum Sink {
    GeoJson(GeoJsonWriter<Vec<u8>>),
    Kml(KmlDocWriter<Vec<u8>>),
    Kmz(KmlDocWriter<KmzWriter<Vec<u8>>>),
    Csv(CsvWriter<Vec<u8>>),
}

/// Why a streamed body stopped early.
/// Rows read ahead of the writer: bounds an export's memory whatever the site's size.
pub(crate) const ROWS_IN_FLIGHT: usize = 256;

#[derive(Debug, thiserror::Error)]
pub(crate) enum StreamError {
    /// The client went away: nothing to report.
    #[error("the client went away")]
    Closed,
    /// The store or a writer failed: the body is cut short so the client sees the failure.
    #[error("{0}")]
    Failed(String),
}

impl From<StoreError> for StreamError {
    fn from(e: StoreError) -> Self {
        StreamError::Failed(e.to_string())
    }
}

impl From<io::Error> for StreamError {
    fn from(e: io::Error) -> Self {
        StreamError::Failed(e.to_string())
    }
}

/// One piece of a streamed body.
pub(crate) type Chunk = Result<Bytes, io::Error>;

/// Hands `buf` to the client once it passes [`CHUNK`] bytes.
pub(crate) async fn send_if_full(
    buf: &mut Vec<u8>,
    tx: &tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    if buf.len() >= CHUNK {
        send(std::mem::take(buf), tx).await?;
    }
    Ok(())
}

/// Hands `buf` to the client.
pub(crate) async fn send(
    buf: Vec<u8>,
    tx: &tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    tx.send(Ok(Bytes::from(buf)))
        .await
        .map_err(|_| StreamError::Closed)
}

/// A response body fed by `produce`, run as its own task; a failure mid-stream is logged
/// (`what` says of what) and aborts the body.
pub(crate) fn streamed_body<F>(
    what: &'static str,
    site: String,
    produce: impl FnOnce(tokio::sync::mpsc::Sender<Chunk>) -> F,
) -> Body
where
    F: std::future::Future<Output = Result<(), StreamError>> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel::<Chunk>(4);
    let err_tx = tx.clone();
    let work = produce(tx);
    tokio::spawn(async move {
        if let Err(StreamError::Failed(e)) = work.await {
            tracing::error!(site = %site, error = %e, "{what} failed mid-stream");
            let _ = err_tx.send(Err(io::Error::other(e))).await;
        }
    });
    // Fused: a body layer (gzip) may poll again after the end, which an unfused `unfold`
    // answers with a panic.
    Body::from_stream(futures_util::StreamExt::fuse(futures_util::stream::unfold(
        rx,
        |mut rx| async move { rx.recv().await.map(|chunk| (chunk, rx)) },
    )))
}

impl Sink {
    fn new(format: Format, name: &str) -> Result<Sink, StreamError> {
        let w = |e: &dyn std::fmt::Display| StreamError::Failed(e.to_string());
        Ok(match format {
            Format::GeoJson => Sink::GeoJson(GeoJsonWriter::new(Vec::new()).map_err(|e| w(&e))?),
            Format::Kml => Sink::Kml(KmlDocWriter::new(Vec::new(), name).map_err(|e| w(&e))?),
            Format::Kmz => {
                let zip = KmzWriter::new(Vec::new(), chrono::Utc::now()).map_err(|e| w(&e))?;
                Sink::Kmz(KmlDocWriter::new(zip, name).map_err(|e| w(&e))?)
            }
            Format::Csv => Sink::Csv(CsvWriter::new(Vec::new()).map_err(|e| w(&e))?),
        })
    }

    fn write(&mut self, d: &DefectSummary) -> Result<(), StreamError> {
        let r = match self {
            Sink::GeoJson(x) => x.write(d).map_err(|e| e.to_string()),
            Sink::Kml(x) => x.write(d).map_err(|e| e.to_string()),
            Sink::Kmz(x) => x.write(d).map_err(|e| e.to_string()),
            Sink::Csv(x) => x.write(d).map_err(|e| e.to_string()),
        };
        r.map_err(StreamError::Failed)
    }

    fn buffer(&mut self) -> &mut Vec<u8> {
        match self {
            Sink::GeoJson(x) => x.get_mut(),
            Sink::Kml(x) => x.get_mut(),
            Sink::Kmz(x) => x.get_mut().get_mut(),
            Sink::Csv(x) => x.get_mut(),
        }
    }

    fn finish(self) -> Result<Vec<u8>, StreamError> {
        let r = match self {
            Sink::GeoJson(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
            Sink::Kml(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
            Sink::Kmz(x) => x
                .finish()
                .map_err(|e| e.to_string())
                .and_then(|(zip, _)| zip.finish().map_err(|e| e.to_string())),
            Sink::Csv(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
        };
        r.map_err(StreamError::Failed)
    }
}

async fn produce(
    state: AppState,
    site_id: String,
    q: DefectQuery,
    format: Format,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    let mut sink = Sink::new(format, &format!("{site_id} defects"))?;
    let (rows_tx, rows) = tokio::sync::mpsc::channel(ROWS_IN_FLIGHT);
    let reader = state.store.stream_defects(&site_id, &q, rows_tx);
    let writer = async {
        // Owned here: when writing fails the receiver goes, and the reader stops.
        let mut rows = rows;
        while let Some(d) = rows.recv().await {
            sink.write(&d)?;
            send_if_full(sink.buffer(), &tx).await?;
        }
        Ok::<_, StreamError>(())
    };
    let (read, written) = tokio::join!(reader, writer);
    // A write failure (client gone) drops the receiver, which ends the read quietly.
    written?;
    read?;
    send(sink.finish()?, &tx).await
}

/// The checks every export-like endpoint (exports, map) makes, in order: the token (header
/// or `access_token`), the right to read the site, the filters, the site's existence (read
/// with its version: the answer's entity tag for `what`, [`super::cache`]).
pub(crate) async fn authorised_filters(
    state: &AppState,
    headers: &HeaderMap,
    site_id: &str,
    raw: Option<&str>,
    what: &str,
) -> Result<(super::QueryAuth, DefectQuery, super::cache::Tag), ApiError> {
    let auth = principal_or_query_token(state, headers, raw).await?;
    Reader::Dashboard.check(&auth.principal, site_id)?;
    let q =
        super::query::parse_query(auth.rest.as_deref(), false).map_err(ApiError::InvalidRequest)?;
    let tag = super::cache::site_tag(state, site_id, what, auth.rest.as_deref()).await?;
    Ok((auth, q, tag))
}

/// Streams the site's defects matching the query in `format`.
pub async fn export(
    state: &AppState,
    headers: &HeaderMap,
    site_id: String,
    raw: Option<String>,
    format: Format,
) -> Result<Response, ApiError> {
    let (_, q, tag) =
        authorised_filters(state, headers, &site_id, raw.as_deref(), format.extension()).await?;
    if let Some(r) = super::cache::unchanged(headers, &tag) {
        return Ok(r);
    }
    let task_state = state.clone();
    let body = streamed_body("export", site_id.clone(), |tx| {
        produce(task_state, site_id.clone(), q, format, tx)
    });
    Ok((
        [
            (header::CONTENT_TYPE, format.content_type().to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!(
                    "inline; filename=\"{}-defects.{}\"",
                    site_id.replace(
                        |c: char| !c.is_ascii_alphanumeric() && c != '-' && c != '_',
                        "_"
                    ),
                    format.extension()
                ),
            ),
            (
                header::ETAG,
                tag.header().to_str().unwrap_or_default().to_string(),
            ),
            (header::CACHE_CONTROL, super::cache::REVALIDATE.to_string()),
        ],
        body,
    )
        .into_response())
}

/// `GET /api/v1/sites/{site_id}/defects.geojson`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.geojson",
    tag = "exports",
    summary = "The site's defects as RFC 7946 FeatureCollection, streamed",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "Every matching defect", body = Object, content_type = "application/geo+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn geojson(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::GeoJson).await
}

/// `GET /api/v1/sites/{site_id}/defects.kml`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.kml",
    tag = "exports",
    summary = "The site's defects as KML 2.2 document, styled by severity, streamed",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "Every matching defect", body = String, content_type = "application/vnd.google-earth.kml+xml"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn kml(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::Kml).await
}

/// `GET /api/v1/sites/{site_id}/defects.kmz`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.kmz",
    tag = "exports",
    summary = "The site's defects as KMZ (the KML document zipped), streamed",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "Every matching defect", body = Vec<u8>, content_type = "application/vnd.google-earth.kmz"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn kmz(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::Kmz).await
}

/// `GET /api/v1/sites/{site_id}/defects.csv`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.csv",
    tag = "exports",
    summary = "The site's defects as CSV for spreadsheets, streamed",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "Every matching defect", body = String, content_type = "text/csv"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn csv(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::Csv).await
}

/// Refresh intervals a network link may ask for, seconds.
pub const REFRESH_S: std::ops::RangeInclusive<u32> = 10..=86_400;

/// The base URL links point at: the configured `public_url`; else the request's own host
/// (`Host`, when it is plain) with the scheme the service speaks, or the one a trusted
/// proxy says in `X-Forwarded-Proto` (a client's own claim is not believed); else the
/// listen address.
fn base_url(state: &AppState, headers: &HeaderMap, peer: Option<std::net::IpAddr>) -> String {
    if let Some(u) = &state.config.public_url {
        return u.clone();
    }
    let plain = |s: &str| {
        !s.is_empty()
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b".-:[]".contains(&b))
    };
    let own = if state.config.https.is_some() {
        "https"
    } else {
        "http"
    };
    let from_proxy =
        peer.is_some_and(|p| state.config.trusted_proxies.iter().any(|c| c.contains(p)));
    let proto = headers
        .get("x-forwarded-proto")
        .and_then(|v| v.to_str().ok())
        .filter(|p| from_proxy && (*p == "https" || *p == "http"))
        .unwrap_or(own);
    match headers.get(header::HOST).and_then(|v| v.to_str().ok()) {
        Some(h) if plain(h) => format!("{proto}://{h}"),
        _ => format!("{own}://{}", state.config.listen),
    }
}

/// `GET /api/v1/sites/{site_id}/network-link.kml`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/network-link.kml",
    tag = "exports",
    summary = "A KML NetworkLink that keeps the site's defects live in Google Earth",
    description = "Open it in Google Earth: it loads `defects.kmz` with the same filters every `refresh_s` seconds. The link carries the caller's token as `access_token` (Google Earth sends no headers), so it is made only for a viewer token bound to this site alone (403 otherwise): a file made for sharing never holds a token that can do more.",
    params(("site_id" = String, Path, description = "The site"),
        ("refresh_s" = Option<u32>, Query, description = "Seconds between reloads, [10, 86400] (default 300)"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "The NetworkLink document", body = String, content_type = "application/vnd.google-earth.kml+xml"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn network_link(
    State(state): State<AppState>,
    peer: Option<axum::Extension<axum::extract::ConnectInfo<std::net::SocketAddr>>>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let auth = principal_or_query_token(&state, &headers, raw.as_deref()).await?;
    Reader::Dashboard.check(&auth.principal, &site_id)?;
    let (refresh, rest) = take_param(auth.rest.as_deref(), "refresh_s")?;
    let refresh_s = match refresh {
        None => 300,
        Some(v) => match v.trim().parse::<u32>() {
            Ok(n) if REFRESH_S.contains(&n) => n,
            _ => {
                return Err(ApiError::field(
                    "/refresh_s",
                    pvfleet_core::report::ProblemKind::OutOfRange,
                    format!(
                        "must be a whole number of seconds within [{}, {}], got {v:?}",
                        REFRESH_S.start(),
                        REFRESH_S.end()
                    ),
                ))
            }
        },
    };
    // The filters are checked here, so a bad link fails now, not in Google Earth later.
    super::query::parse_query(rest.as_deref(), false).map_err(ApiError::InvalidRequest)?;
    super::query::require_site(&state, &site_id).await?;
    // The document carries its token in a file made for sharing (Google Earth sends no
    // headers): only a token that can do no more than read this one site may go into it.
    let p = &auth.principal;
    if p.role != crate::auth::Role::Viewer || p.site_ids != [site_id.as_str()] {
        return Err(ApiError::Forbidden(format!(
            "a network link carries its token in a file made for sharing: ask with a viewer token bound to site {site_id} alone (pvfleet token create --role viewer --site {site_id} --label \"Google Earth\"), which can be revoked on its own"
        )));
    }
    let mut query = rest.unwrap_or_default();
    if !query.is_empty() {
        query.push('&');
    }
    query.push_str("access_token=");
    query.push_str(&super::query::encode_component(&auth.token));
    let href = format!(
        "{}/api/v1/sites/{}/defects.kmz?{query}",
        base_url(&state, &headers, peer.map(|c| c.0 .0.ip())),
        super::query::encode_component(&site_id),
    );
    let doc = pvfleet_core::export::kml::network_link(
        &format!("{site_id} defects (live)"),
        &href,
        refresh_s,
    );
    Ok((
        [
            (header::CONTENT_TYPE, Format::Kml.content_type().to_string()),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        doc,
    )
        .into_response())
}
