//! What a browser map needs, compactly: `GET /api/v1/sites/{site_id}/map/points` (each
//! matching defect as one short row: id, position, CoA, class, evidence, status, ΔT; the
//! list's filters) and `GET /api/v1/sites/{site_id}/map/modules` (the layout's footprints
//! as flat coordinate lists, and the site's extent). 100,000 defects are 5.7 MB of
//! rows (1.5 MB gzipped) instead of the 78 MB GeoJSON. Both stream from the store in
//! constant memory, like the exports, and carry the site's entity tag.

use super::error::ApiError;
use super::export::{send, send_if_full, streamed_body, Chunk, StreamError, ROWS_IN_FLIGHT};
use crate::state::AppState;
use crate::store::{DefectPoint, Store};
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue};
use axum::response::{IntoResponse, Response};
use pvfleet_core::evidence::EvidenceState;
use pvfleet_core::export::svg::MapBounds;
use pvfleet_core::taxonomy::DefectClass;
use serde_json::{json, Value};

/// The columns of a point row, in order.
pub const POINT_COLUMNS: [&str; 8] = [
    "defect_id",
    "lat",
    "lon",
    "coa",
    "class",
    "evidence",
    "status",
    "delta_t_k",
];

/// Degrees to 7 decimals (about 1 cm): all a map can show, and a third shorter.
fn deg(x: f64) -> f64 {
    (x * 1e7).round() / 1e7
}

/// The index of `name` in `names`, as the row writes it.
fn index_of(names: &[&str], name: &str) -> Option<usize> {
    names.iter().position(|n| *n == name)
}

/// One defect as a point row.
fn point_row(d: &DefectPoint, classes: &[&str], evidence: &[&str]) -> Value {
    json!([
        d.defect_id,
        deg(d.lat),
        deg(d.lon),
        d.coa,
        index_of(classes, &d.class),
        index_of(evidence, &d.evidence_state),
        index_of(&super::query::STATUSES, &d.status),
        d.delta_t_k.map(|t| (t * 10.0).round() / 10.0),
    ])
}

async fn produce_points(
    state: AppState,
    site_id: String,
    q: crate::store::DefectQuery,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    let classes: Vec<&str> = DefectClass::ALL.iter().map(|c| c.name()).collect();
    let evidence: Vec<&str> = EvidenceState::ALL.iter().map(|e| e.name()).collect();
    let header = json!({
        "site_id": site_id,
        "columns": POINT_COLUMNS,
        "classes": classes,
        "evidence_states": evidence,
        "statuses": super::query::STATUSES,
    });
    let (rows_tx, rows) = tokio::sync::mpsc::channel(ROWS_IN_FLIGHT);
    let reader = state.store.stream_points(&site_id, &q, rows_tx);
    stream_object(
        header,
        "rows",
        reader,
        rows,
        |d| point_row(d, &classes, &evidence),
        &tx,
    )
    .await
}

/// Streams the JSON object `header` with one more member, `key`: an array of what `rows`
/// receives while `reader` fills it, each as `row` writes it.
async fn stream_object<T, R: serde::Serialize>(
    header: Value,
    key: &str,
    reader: impl std::future::Future<Output = Result<(), crate::store::StoreError>>,
    mut rows: tokio::sync::mpsc::Receiver<T>,
    row: impl Fn(&T) -> R,
    tx: &tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    let failed = |e: serde_json::Error| StreamError::Failed(e.to_string());
    let mut buf = serde_json::to_vec(&header).map_err(failed)?;
    // Reopen the object for the array.
    buf.pop();
    buf.extend_from_slice(if buf.len() > 1 { b"," } else { b"" });
    serde_json::to_writer(&mut buf, key).map_err(failed)?;
    buf.extend_from_slice(b":[");
    let writer = async {
        let mut first = true;
        while let Some(item) = rows.recv().await {
            if !first {
                buf.push(b',');
            }
            first = false;
            serde_json::to_writer(&mut buf, &row(&item)).map_err(failed)?;
            send_if_full(&mut buf, tx).await?;
        }
        Ok::<_, StreamError>(())
    };
    let (read, written) = tokio::join!(reader, writer);
    // A write failure (client gone) drops the receiver, which ends the read quietly.
    written?;
    read?;
    buf.extend_from_slice(b"]}");
    send(buf, tx).await
}

fn json_stream(tag: &super::cache::Tag, body: axum::body::Body) -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            ),
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static(super::cache::REVALIDATE),
            ),
            (header::ETAG, tag.header()),
        ],
        body,
    )
        .into_response()
}

/// `GET /api/v1/sites/{site_id}/map/points`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/map/points",
    tag = "exports",
    summary = "The site's defects as compact point rows, for a browser map",
    description = "One row per matching defect (the list's filters), in `columns` order: `[defect_id, lat, lon, coa, class, evidence, status, delta_t_k]`, where `class`, `evidence` and `status` index the `classes`, `evidence_states` and `statuses` arrays of the same answer (null when unknown), positions are WGS84 degrees to 7 decimals and ΔT is in K to 0.1 (null without one). Streamed; gzip when asked for.",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "`{site_id, columns, classes, evidence_states, statuses, rows}`", body = Object, content_type = "application/json"),
        (status = 304, description = "Unchanged since the entity tag given in If-None-Match"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn points(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let (_, q, tag) =
        super::export::authorised_filters(&state, &headers, &site_id, raw.as_deref(), "points")
            .await?;
    if let Some(r) = super::cache::unchanged(&headers, &tag) {
        return Ok(r);
    }
    let body = streamed_body("map points", site_id.clone(), |tx| {
        produce_points(state.clone(), site_id.clone(), q, tx)
    });
    Ok(json_stream(&tag, body))
}

async fn produce_modules(
    state: AppState,
    site_id: String,
    extent: Option<MapBounds>,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    let extent_json = extent.map(|b| {
        [
            deg(b.min_lon),
            deg(b.min_lat),
            deg(b.max_lon),
            deg(b.max_lat),
        ]
    });
    let header = json!({ "site_id": site_id, "extent": extent_json });
    let (modules_tx, modules) = tokio::sync::mpsc::channel(ROWS_IN_FLIGHT);
    // An empty site has no extent and no modules: the sender goes at once, the array is empty.
    let reader = async {
        match extent {
            Some(b) => state.store.stream_modules(&site_id, b, modules_tx).await,
            None => {
                drop(modules_tx);
                Ok(())
            }
        }
    };
    let flat = |ring: &Vec<pvfleet_core::geodesy::LatLon>| -> Vec<f64> {
        ring.iter()
            .flat_map(|p| [deg(p.lat_deg), deg(p.lon_deg)])
            .collect()
    };
    stream_object(header, "modules", reader, modules, flat, &tx).await
}

/// `GET /api/v1/sites/{site_id}/map/modules`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/map/modules",
    tag = "exports",
    summary = "The site's module footprints and extent, for a browser map",
    description = "`extent` is `[min_lon, min_lat, max_lon, max_lat]` of the modules, boundary and defects (null for an empty site); `modules` holds each module's footprint as a flat `[lat, lon, lat, lon, …]` list (an open ring, WGS84 degrees to 7 decimals), in module order; empty without a layout. Streamed; gzip when asked for.",
    params(("site_id" = String, Path, description = "The site"), super::schema::QueryToken),
    responses(
        (status = 200, description = "`{site_id, extent, modules}`", body = Object, content_type = "application/json"),
        (status = 304, description = "Unchanged since the entity tag given in If-None-Match"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn modules(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let auth = super::principal_or_query_token(&state, &headers, raw.as_deref()).await?;
    super::Reader::Dashboard.check(&auth.principal, &site_id)?;
    super::query::only_params(auth.rest.as_deref(), &[])?;
    let tag = super::cache::site_tag(&state, &site_id, "modules", None).await?;
    if let Some(r) = super::cache::unchanged(&headers, &tag) {
        return Ok(r);
    }
    let extent = state.store.site_extent(&site_id).await?;
    let body = streamed_body("map modules", site_id.clone(), |tx| {
        produce_modules(state.clone(), site_id.clone(), extent, tx)
    });
    Ok(json_stream(&tag, body))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degrees_keep_a_centimetre() {
        assert_eq!(deg(49.407_251_234_9), 49.407_251_2);
        assert_eq!(deg(-0.000_000_06), -0.000_000_1);
    }
}
