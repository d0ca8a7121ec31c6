//! KMZ, the KML NetworkLink for Google Earth, and the SVG map, against real PostGIS.

use crate::helpers::*;
use pvfleet::auth::Role;
use serde_json::Value;

/// Site S1 with `n` defects 5 m apart in a row ([`row_report`]).
async fn row_of_defects(app: &TestApp, n: usize) {
    let (status, res) = app.post_report(&app.ingest_u1, &row_report(n)).await;
    assert_eq!(status, 201, "{res}");
}

async fn get_bytes(app: &TestApp, url: &str, token: Option<&str>) -> (u16, String, Vec<u8>) {
    let mut r = app.http.get(url);
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let r = r.send().await.unwrap();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (r.status().as_u16(), ct, r.bytes().await.unwrap().to_vec())
}

#[tokio::test]
async fn kmz_holds_the_same_placemarks_as_kml() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    row_of_defects(&app, 12).await;
    let (status, ct, zip) = get_bytes(
        &app,
        &app.url("/api/v1/sites/S1/defects.kmz?class=junction_box_heat"),
        Some(&viewer),
    )
    .await;
    assert_eq!(status, 200);
    assert_eq!(ct, "application/vnd.google-earth.kmz");
    assert_eq!(&zip[..2], b"PK");
    let doc = String::from_utf8(pvfleet_core::export::kmz::read_doc(&zip).unwrap()).unwrap();
    let (_, kml) = app
        .get(
            "/api/v1/sites/S1/defects.kml?class=junction_box_heat",
            &viewer,
        )
        .await;
    assert_eq!(doc.matches("<Placemark").count(), 6);
    assert_eq!(doc, kml, "the KMZ's doc.kml is the KML export");
    app.stop().await;
}

#[tokio::test]
async fn a_network_link_points_google_earth_at_the_live_kmz() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    row_of_defects(&app, 10).await;
    let (status, doc) = app
        .get(
            "/api/v1/sites/S1/network-link.kml?refresh_s=60&severity=safety",
            &viewer,
        )
        .await;
    assert_eq!(status, 200, "{doc}");
    assert!(
        doc.contains("<refreshMode>onInterval</refreshMode>"),
        "{doc}"
    );
    assert!(
        doc.contains("<refreshInterval>60</refreshInterval>"),
        "{doc}"
    );
    let href = doc
        .split("<href>")
        .nth(1)
        .and_then(|s| s.split("</href>").next())
        .unwrap()
        .replace("&amp;", "&");
    assert!(
        href.starts_with(&format!("http://{}/api/v1/sites/S1/defects.kmz?", app.addr)),
        "{href}"
    );
    assert!(
        href.contains("severity=safety") && !href.contains("refresh_s"),
        "{href}"
    );
    // Google Earth follows the link with no headers: the token travels in the link.
    let (status, _, zip) = get_bytes(&app, &href, None).await;
    assert_eq!(status, 200);
    let kml = String::from_utf8(pvfleet_core::export::kmz::read_doc(&zip).unwrap()).unwrap();
    assert_eq!(kml.matches("<Placemark").count(), 5, "the CoA 3 half");
    // A link that would fail in Google Earth later fails now.
    for (q, pointer) in [("refresh_s=5", "/refresh_s"), ("min_conf=2", "/min_conf")] {
        let (status, body) = app
            .get(&format!("/api/v1/sites/S1/network-link.kml?{q}"), &viewer)
            .await;
        assert_eq!(status, 422, "{q}: {body}");
        let p: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(p["errors"][0]["pointer"], pointer, "{body}");
    }
    let (status, _) = app
        .get("/api/v1/sites/NOPE/network-link.kml", &app.admin)
        .await;
    assert_eq!(status, 404);
    // Found by the hostile probe: the link embedded whatever token asked for it, an admin's
    // included, in a file made for sharing. Only a viewer token of this site alone goes in.
    let wide = token(&app.store, Role::Viewer, &["S1", "S2"], None).await;
    let operator = token(&app.store, Role::Operator, &["S1"], None).await;
    for (who, t) in [
        ("admin", &app.admin),
        ("two-site viewer", &wide),
        ("operator", &operator),
    ] {
        let (status, body) = app.get("/api/v1/sites/S1/network-link.kml", t).await;
        assert_eq!(status, 403, "{who}: {body}");
        assert!(
            body.contains("viewer token bound to site S1 alone"),
            "{body}"
        );
    }
    // The KMZ fetched with the token in the URL is never cached with it.
    let r = app.http.get(&href).send().await.unwrap();
    assert_eq!(r.headers()["cache-control"], "no-store");
    // Without public_url, a client's own X-Forwarded-Proto is not believed.
    let r = app
        .http
        .get(app.url("/api/v1/sites/S1/network-link.kml"))
        .bearer_auth(&viewer)
        .header("x-forwarded-proto", "https")
        .send()
        .await
        .unwrap();
    let doc = r.text().await.unwrap();
    assert!(
        doc.contains(&format!("<href>http://{}/", app.addr)),
        "{doc}"
    );
    app.stop().await;
}

#[tokio::test]
async fn the_map_draws_every_defect_by_severity_over_the_layout() {
    let app = spawn_app().await;
    let viewer = token(&app.store, Role::Viewer, &["S1"], None).await;
    let (status, ct, empty) =
        get_bytes(&app, &app.url("/api/v1/sites/S1/map.svg"), Some(&viewer)).await;
    assert_eq!((status, ct.as_str()), (200, "image/svg+xml"));
    assert!(String::from_utf8(empty)
        .unwrap()
        .contains("No defects to show"));
    let r = app
        .post(
            "/api/v1/admin/sites/S1/layout",
            &app.admin,
            crate::consolidation::table_layout(),
        )
        .await;
    assert_eq!(r.status(), 200);
    row_of_defects(&app, 8).await;
    let (status, svg) = app.get("/api/v1/sites/S1/map.svg", &viewer).await;
    assert_eq!(status, 200);
    // Reports without coverage: every defect unconfirmed, and the tooltip says so.
    assert_eq!(svg.matches(" sightings · unconfirmed</title>").count(), 8);
    assert!(svg.contains("CoA 2 · thermal abnormality (4)"), "{svg}");
    assert!(svg.contains("CoA 3 · safety relevant (4)"));
    assert!(svg.contains("module (12)"));
    assert!(svg.contains("id=\"north-arrow\"") && svg.contains("id=\"scale-bar\""));
    // CoA 3 is drawn last, on top.
    let last_thermal = svg.rfind("CoA 2 · 1 sightings").unwrap();
    let first_safety = svg.find("CoA 3 · 1 sightings").unwrap();
    assert!(last_thermal < first_safety);
    // Filters choose the defects; the frame stays the site's.
    let (_, only) = app
        .get("/api/v1/sites/S1/map.svg?severity=safety", &viewer)
        .await;
    assert_eq!(only.matches(" sightings · unconfirmed</title>").count(), 4);
    let frame = |s: &str| {
        s.split("viewBox=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap()
            .to_string()
    };
    assert_eq!(frame(&svg), frame(&only));
    let (status, body) = app.get("/api/v1/sites/S1/map.svg?bbox=1,2", &viewer).await;
    assert_eq!(status, 422, "{body}");
    let (status, _) = app.get("/api/v1/sites/S2/map.svg", &viewer).await;
    assert_eq!(status, 403);
    app.stop().await;
}

/// Dashboards and GIS tools that ask again with `If-None-Match` get 304 until something the
/// answer shows changes: a report, a status change, a severity change.
async fn unchanged_answers_are_304_until_the_site_changes(b: Backend) {
    let app = spawn_app_on(b, None, "", None).await;
    row_of_defects(&app, 4).await;
    let get = |path: String, tag: Option<String>| {
        let mut r = app.http.get(app.url(&path)).bearer_auth(&app.admin);
        if let Some(t) = tag {
            r = r.header("if-none-match", t);
        }
        async move {
            let r = r.send().await.unwrap();
            let tag = r
                .headers()
                .get("etag")
                .map(|v| v.to_str().unwrap().to_string());
            (r.status().as_u16(), tag, r.bytes().await.unwrap().len())
        }
    };
    let paths = [
        "/api/v1/sites/S1/defects",
        "/api/v1/sites/S1/defects.kml",
        "/api/v1/sites/S1/defects.kmz",
        "/api/v1/sites/S1/defects.geojson?severity=safety",
        "/api/v1/sites/S1/defects.csv",
        "/api/v1/sites/S1/map.svg",
    ];
    let mut tags = Vec::new();
    for p in paths {
        let (status, tag, len) = get(p.into(), None).await;
        assert_eq!(status, 200, "{p}");
        let tag = tag.unwrap_or_else(|| panic!("{p}: no ETag"));
        assert!(tag.starts_with("W/\""), "{p}: {tag}");
        assert!(len > 0);
        let (status, again, len) = get(p.into(), Some(tag.clone())).await;
        assert_eq!((status, len), (304, 0), "{p}");
        assert_eq!(again.as_deref(), Some(tag.as_str()), "{p}");
        tags.push(tag);
    }
    // Another query is another answer.
    let (_, other, _) = get("/api/v1/sites/S1/defects.geojson".into(), None).await;
    assert_ne!(other.as_deref(), Some(tags[3].as_str()));
    // A new report changes every answer.
    let p = at(100.0, 0.5);
    let r = report(
        "r-more",
        "S1",
        "U1",
        vec![detection("x", "hotspot_single", 0.9, p.0, p.1)],
    );
    assert_eq!(app.post_report(&app.ingest_u1, &r).await.0, 201);
    for (p, old) in paths.iter().zip(&tags) {
        let (status, tag, _) = get(p.to_string(), Some(old.clone())).await;
        assert_eq!(status, 200, "{p} after a report");
        assert_ne!(tag.as_deref(), Some(old.as_str()));
    }
    // So does an operator's status change.
    let (_, tag, _) = get(paths[1].into(), None).await;
    let list: Value = app.get_json("/api/v1/sites/S1/defects", &app.admin).await;
    let id = list["defects"][0]["defect_id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = app
        .http
        .patch(app.url(&format!("/api/v1/sites/S1/defects/{id}")))
        .bearer_auth(&app.admin)
        .json(&serde_json::json!({"status": "acknowledged"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let (status, _, _) = get(paths[1].into(), tag).await;
    assert_eq!(status, 200, "after a status change");
    // A status change with If-Match: the defect's ETag as read, refused (412) once stale.
    let url = app.url(&format!("/api/v1/sites/S1/defects/{id}"));
    let r = app
        .http
        .get(&url)
        .bearer_auth(&app.admin)
        .send()
        .await
        .unwrap();
    let read = r.headers()["etag"].to_str().unwrap().to_string();
    assert!(!read.starts_with("W/"), "a strong tag: {read}");
    let patch = |if_match: &str, status: &str| {
        app.http
            .patch(&url)
            .bearer_auth(&app.admin)
            .header("if-match", if_match)
            .json(&serde_json::json!({"status": status}))
            .send()
    };
    let r = patch(&read, "dispatched").await.unwrap();
    assert_eq!(r.status(), 200);
    let next = r.headers()["etag"].to_str().unwrap().to_string();
    assert_ne!(next, read);
    let r = patch(&read, "resolved").await.unwrap();
    assert_eq!(r.status(), 412, "a stale tag");
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = patch(&next, "resolved").await.unwrap();
    assert_eq!(r.status(), 200);
    app.stop().await;
}

on_both!(etags, unchanged_answers_are_304_until_the_site_changes);
