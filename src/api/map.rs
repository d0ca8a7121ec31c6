//! `GET /api/v1/sites/{site_id}/map.svg`: a picture of the site's defects (and its module
//! layout, when it has one) coloured by class of abnormality, with a legend, a scale bar
//! and a north arrow. The list's filters choose the defects; the frame is the site's
//! whole extent (modules, boundary and defects) unless `bbox` zooms in, so maps of one site
//! with different filters line up. Streamed like the exports: memory stays flat.

use super::error::ApiError;
use super::export::{send, send_if_full, streamed_body, Chunk, StreamError};
use crate::state::AppState;
use crate::store::defects::{summary_from_row, summary_query, SortKey};
use crate::store::{Doing, StoreError};
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use pvfleet_core::export::svg::{MapBounds, SvgMapWriter};
use pvfleet_core::geodesy::LatLon;
use sqlx::{PgPool, Row};

/// The extent of the site's modules, boundary and live defects.
async fn site_extent(pool: &PgPool, site_id: &str) -> Result<Option<MapBounds>, StoreError> {
    let row = sqlx::query(
        "SELECT ST_XMin(e), ST_YMin(e), ST_XMax(e), ST_YMax(e) FROM (
           SELECT ST_Extent(g) AS e FROM (
             SELECT d.polygon::geometry AS g FROM defects d
               WHERE d.site_id = $1 AND d.merged_into IS NULL
             UNION ALL SELECT m.footprint::geometry FROM site_modules m WHERE m.site_id = $1
             UNION ALL SELECT s.boundary::geometry FROM sites s
               WHERE s.site_id = $1 AND s.boundary IS NOT NULL) parts) x",
    )
    .bind(site_id)
    .fetch_one(pool)
    .await
    .doing("measuring the site's extent")?;
    let v: [Option<f64>; 4] = [row.get(0), row.get(1), row.get(2), row.get(3)];
    Ok(match v {
        [Some(min_lon), Some(min_lat), Some(max_lon), Some(max_lat)] => Some(MapBounds {
            min_lat,
            min_lon,
            max_lat,
            max_lon,
        }),
        _ => None,
    })
}

fn ring_of(geojson: &str) -> Vec<LatLon> {
    let v: serde_json::Value = serde_json::from_str(geojson).unwrap_or_default();
    v["coordinates"][0]
        .as_array()
        .map(|pts| {
            pts.iter()
                .filter_map(|p| Some(LatLon::new(p[1].as_f64()?, p[0].as_f64()?)))
                .collect()
        })
        .unwrap_or_default()
}

async fn produce(
    state: AppState,
    site_id: String,
    q: crate::store::defects::DefectQuery,
    filtered: bool,
    bounds: Option<MapBounds>,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    use futures_util::TryStreamExt;
    let pool = state.store.pool();
    let subtitle = format!(
        "{} · made {} · WGS84, north up",
        if filtered {
            "defects matching the filters"
        } else {
            "every live defect"
        },
        chrono::Utc::now().format("%Y-%m-%d %H:%M UTC"),
    );
    let mut map = SvgMapWriter::new(
        Vec::new(),
        &format!("{site_id}: defects by class of abnormality"),
        &subtitle,
        bounds,
    )?;
    if let Some(b) = bounds {
        let mut modules = sqlx::query(
            "SELECT ST_AsGeoJSON(footprint::geometry, 8) FROM site_modules
             WHERE site_id = $1
               AND footprint && ST_MakeEnvelope($2, $3, $4, $5, 4326)::geography
             ORDER BY module_idx",
        )
        .bind(&site_id)
        .bind(b.min_lon)
        .bind(b.min_lat)
        .bind(b.max_lon)
        .bind(b.max_lat)
        .fetch(pool);
        while let Some(row) = modules
            .try_next()
            .await
            .doing("reading the module layout")?
        {
            map.write_module(&ring_of(row.get(0)))?;
            send_if_full(map.get_mut(), &tx).await?;
        }
    }
    let mut query = summary_query(&site_id, &q);
    let mut rows = query.build().fetch(pool);
    while let Some(row) = rows.try_next().await.doing("reading defects to map")? {
        map.write_defect(&summary_from_row(&row))?;
        send_if_full(map.get_mut(), &tx).await?;
    }
    let (rest, _) = map.finish()?;
    send(rest, &tx).await
}

/// `GET /api/v1/sites/{site_id}/map.svg`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/map.svg",
    tag = "exports",
    summary = "An SVG map of the site's defects by severity, with legend, scale bar and north arrow",
    description = "Defects are drawn by their polygon (or a dot when too small to see) in the colour of their class of abnormality, CoA 3 on top; the site's module layout, when imported, in grey. The frame is the site's extent, or `bbox`.",
    params(("site_id" = String, Path, description = "The site"),
        super::openapi::DefectFilters, super::openapi::QueryToken),
    responses(
        (status = 200, description = "The map", body = String, content_type = "image/svg+xml"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::openapi::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn map_svg(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let (auth, mut q) =
        super::export::authorised_filters(&state, &headers, &site_id, raw.as_deref()).await?;
    let bounds = match q.bbox {
        // A box across the antimeridian is drawn as the site's extent.
        Some([w, s, e, n]) if w <= e => Some(MapBounds {
            min_lat: s,
            min_lon: w,
            max_lat: n,
            max_lon: e,
        }),
        _ => site_extent(state.store.pool(), &site_id).await?,
    };
    // Least severe first, so CoA 3 is drawn on top.
    q.sort = SortKey::Severity;
    q.desc = false;
    let filtered = auth.rest.as_deref().is_some_and(|r| !r.is_empty());
    let body = streamed_body("map", site_id.clone(), |tx| {
        produce(state.clone(), site_id.clone(), q, filtered, bounds, tx)
    });
    Ok((
        [
            (header::CONTENT_TYPE, "image/svg+xml"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
        .into_response())
}
