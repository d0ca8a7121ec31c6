//! What an inspection (a survey campaign: a named group of a site's flights) covered: which
//! of the site's modules its frames imaged, from the reports' coverage polygons. Pure; the
//! service reads the polygons and modules from its store.

use crate::geodesy::{ring_contains, LatLon};
use std::collections::HashMap;

/// Cell of the polygon index, degrees (about 100 m of latitude): a camera footprint or a
/// coverage strip spans a few cells.
const CELL_DEG: f64 = 0.001;

fn cell(p: LatLon) -> (i64, i64) {
    (
        (p.lat_deg / CELL_DEG).floor() as i64,
        (p.lon_deg / CELL_DEG).floor() as i64,
    )
}

/// Which of these points (module centroids) lie inside any of the polygons (`[lat, lon]`
/// rings), each point tested only against the polygons whose box reaches its cell.
pub fn imaged(points: &[LatLon], polygons: &[Vec<LatLon>]) -> Vec<bool> {
    let mut boxes = Vec::with_capacity(polygons.len());
    let mut index: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (k, ring) in polygons.iter().enumerate() {
        if ring.len() < 3 {
            boxes.push(None);
            continue;
        }
        let (mut s, mut w, mut n, mut e) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in ring {
            s = s.min(p.lat_deg);
            w = w.min(p.lon_deg);
            n = n.max(p.lat_deg);
            e = e.max(p.lon_deg);
        }
        boxes.push(Some([s, w, n, e]));
        let (c0, c1) = (cell(LatLon::new(s, w)), cell(LatLon::new(n, e)));
        // A polygon of absurd extent would flood the index: its cells are capped, and it is
        // then tested against every point instead.
        if (c1.0 - c0.0 + 1) * (c1.1 - c0.1 + 1) > 10_000 {
            index.entry((i64::MIN, i64::MIN)).or_default().push(k);
            continue;
        }
        for a in c0.0..=c1.0 {
            for b in c0.1..=c1.1 {
                index.entry((a, b)).or_default().push(k);
            }
        }
    }
    let everywhere = index
        .get(&(i64::MIN, i64::MIN))
        .cloned()
        .unwrap_or_default();
    points
        .iter()
        .map(|&p| {
            let near = index.get(&cell(p)).map(Vec::as_slice).unwrap_or(&[]);
            near.iter().chain(&everywhere).any(|&k| {
                boxes[k].is_some_and(|[s, w, n, e]| {
                    p.lat_deg >= s
                        && p.lat_deg <= n
                        && p.lon_deg >= w
                        && p.lon_deg <= e
                        && ring_contains(&polygons[k], p)
                })
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::destination;
    use crate::rng::Rng;

    fn square(c: LatLon, half_m: f64) -> Vec<LatLon> {
        [45.0, 135.0, 225.0, 315.0]
            .iter()
            .map(|b| destination(c, *b, half_m * std::f64::consts::SQRT_2))
            .collect()
    }

    #[test]
    fn points_inside_any_polygon_are_imaged() {
        let o = LatLon::new(49.4, 26.98);
        let polys = vec![square(o, 10.0), square(destination(o, 90.0, 500.0), 5.0)];
        let pts = [
            o,
            destination(o, 90.0, 9.0),
            destination(o, 90.0, 11.0),
            destination(o, 90.0, 502.0),
            destination(o, 0.0, 300.0),
        ];
        assert_eq!(imaged(&pts, &polys), [true, true, false, true, false]);
        assert_eq!(imaged(&pts, &[]), [false; 5]);
    }

    #[test]
    fn the_index_agrees_with_testing_every_polygon() {
        let mut rng = Rng(7);
        let o = LatLon::new(-18.88, -70.11);
        let polys: Vec<Vec<LatLon>> = (0..40)
            .map(|_| {
                let c = destination(o, rng.unit() * 360.0, rng.unit() * 800.0);
                square(c, 5.0 + rng.unit() * 150.0)
            })
            .collect();
        let pts: Vec<LatLon> = (0..2000)
            .map(|_| destination(o, rng.unit() * 360.0, rng.unit() * 1000.0))
            .collect();
        let brute: Vec<bool> = pts
            .iter()
            .map(|&p| polys.iter().any(|r| ring_contains(r, p)))
            .collect();
        assert_eq!(imaged(&pts, &polys), brute);
        assert!(brute.iter().any(|b| *b) && brute.iter().any(|b| !*b));
    }
}
