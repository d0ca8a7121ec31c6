//! `pvfleet consolidate`: report files in, one defect list out.
//!
//! Reports are validated exactly as the service validates them, de-duplicated the way the
//! service does (one copy per UAV and report id; the same id with other content is an
//! error), clustered per site with haversine DBSCAN and merged. Outputs are written to a
//! temporary file beside the target and renamed into place, so a failure never leaves a
//! half-written file.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use pvfleet_core::dbscan::DbscanParams;
use pvfleet_core::export::geojson::GeoJsonWriter;
use pvfleet_core::export::kml::KmlDocWriter;
use pvfleet_core::merge::DefectSummary;
use pvfleet_core::report::{parse_report, Limits, Report};
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Arguments of `pvfleet consolidate`.
#[derive(Debug, clap::Args)]
pub struct ConsolidateArgs {
    /// Report files (JSON, v1) or directories searched recursively for `*.json`.
    #[arg(required = true, value_name = "REPORT.json|DIR")]
    pub inputs: Vec<PathBuf>,
    /// DBSCAN radius in metres (great-circle).
    #[arg(long, default_value_t = 1.0, value_name = "METRES")]
    pub eps_m: f64,
    /// DBSCAN minimum neighbourhood size, the point itself included.
    #[arg(long, default_value_t = 2, value_name = "N")]
    pub min_pts: usize,
    /// Write the defects as an RFC 7946 GeoJSON FeatureCollection here.
    #[arg(long, value_name = "OUT.geojson")]
    pub geojson: Option<PathBuf>,
    /// Write the defects as a KML 2.2 document here.
    #[arg(long, value_name = "OUT.kml")]
    pub kml: Option<PathBuf>,
    /// Skip invalid reports (each is reported on stderr) instead of refusing to write.
    #[arg(long)]
    pub skip_invalid: bool,
}

/// Expands the inputs into report files: files as given, directories searched recursively
/// for `*.json`, in sorted order.
fn report_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        let mut entries: Vec<PathBuf> = fs::read_dir(dir)
            .with_context(|| format!("while reading directory {}", dir.display()))?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()
            .with_context(|| format!("while reading directory {}", dir.display()))?;
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out)?;
            } else if p
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("json"))
            {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for input in inputs {
        if input.is_dir() {
            walk(input, &mut out)?;
        } else if input.exists() {
            out.push(input.clone());
        } else {
            bail!("{} does not exist", input.display());
        }
    }
    if out.is_empty() {
        bail!("no report files (*.json) found in the inputs given");
    }
    Ok(out)
}

/// Writes `path` through a temporary sibling that is renamed into place on success.
fn write_atomically(path: &Path, fill: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let file =
            fs::File::create(&tmp).with_context(|| format!("while creating {}", tmp.display()))?;
        let mut w = BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path).with_context(|| format!("while moving output to {}", path.display()))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.with_context(|| format!("while writing {}", path.display()))
}

/// The reports that were read, after validation and de-duplication.
pub struct Loaded {
    /// Valid, distinct reports.
    pub reports: Vec<Report>,
    /// Files that repeated a report already read (same UAV, id and content).
    pub duplicates: usize,
    /// Invalid files skipped (only with `--skip-invalid`).
    pub skipped: usize,
}

/// Reads, validates and de-duplicates the report files.
pub fn load(files: &[PathBuf], skip_invalid: bool) -> Result<Loaded> {
    let limits = Limits::default();
    let bar = ProgressBar::new(files.len() as u64).with_style(
        ProgressStyle::with_template("{spinner} reading reports {bar:30} {pos}/{len} {wide_msg}")
            .expect("static template"),
    );
    let mut seen: HashMap<(String, String), (PathBuf, Report)> = HashMap::new();
    let mut reports = Vec::new();
    let (mut duplicates, mut skipped) = (0, 0);
    let mut invalid: Vec<String> = Vec::new();
    for path in files {
        bar.set_message(path.display().to_string());
        bar.inc(1);
        let body = fs::read(path).with_context(|| format!("while reading {}", path.display()))?;
        let report = match parse_report(&body, &limits) {
            Ok(r) => r,
            Err(rejection) => {
                let line = format!("{}: {rejection}", path.display());
                if skip_invalid {
                    bar.suspend(|| eprintln!("warning: skipped {line}"));
                    skipped += 1;
                } else {
                    invalid.push(line);
                }
                continue;
            }
        };
        let key = (report.uav.clone(), report.effective_id());
        if let Some((first, earlier)) = seen.get(&key) {
            if *earlier == report {
                duplicates += 1;
                continue;
            }
            bail!(
                "{} reuses report id {:?} of UAV {:?} from {} with different content",
                path.display(),
                key.1,
                key.0,
                first.display()
            );
        }
        seen.insert(key, (path.clone(), report.clone()));
        reports.push(report);
    }
    bar.finish_and_clear();
    if !invalid.is_empty() {
        for line in &invalid[..invalid.len() - 1] {
            eprintln!("invalid: {line}");
        }
        bail!(
            "{} of {} report files are invalid, nothing written (use --skip-invalid to go on without them); last: {}",
            invalid.len(),
            files.len(),
            invalid.last().expect("non-empty")
        );
    }
    Ok(Loaded {
        reports,
        duplicates,
        skipped,
    })
}

/// Consolidates each site on its own; defects carry their `site_id` attribute and their
/// evidence (`evidence_state`, `p_real`, `flights_seen`, `flights_covering`) from the
/// reports' coverage and frame counts, as the service computes it (docs/EVIDENCE.md).
pub fn consolidate_by_site(
    reports: Vec<Report>,
    params: DbscanParams,
) -> Result<Vec<DefectSummary>> {
    use crate::fleet::evidence::{evidence_of, CoverageIndex};
    use pvfleet_core::merge::DefectAccumulator;
    let mut by_site: BTreeMap<String, Vec<Report>> = BTreeMap::new();
    for r in reports {
        by_site.entry(r.site_id.clone()).or_default().push(r);
    }
    let mut all = Vec::new();
    for (site, reports) in by_site {
        let obs = pvfleet_core::observations(&reports);
        let centroids: Vec<_> = obs.iter().map(|o| o.centroid).collect();
        let clustering = pvfleet_core::dbscan::dbscan_haversine(&centroids, params)
            .with_context(|| format!("while clustering site {site}"))?;
        // merge_clusters gives one defect per cluster label, in label order.
        let mut defects = pvfleet_core::merge::merge_clusters(&obs, &clustering);
        let mut members: Vec<Vec<&pvfleet_core::merge::Observation>> =
            vec![Vec::new(); clustering.n_clusters];
        for (o, &l) in obs.iter().zip(&clustering.labels) {
            members[l as usize].push(o);
        }
        let mut coverage = CoverageIndex::default();
        for (seq, r) in reports.iter().enumerate() {
            for row in crate::store::CoverageRow::of_report(r, seq as i64) {
                coverage.add(&row);
            }
        }
        for (d, m) in defects.iter_mut().zip(&members) {
            let e = evidence_of(d, &DefectAccumulator::from_members(m), &coverage);
            for (k, v) in [
                ("site_id", serde_json::json!(site)),
                ("evidence_state", serde_json::json!(e.state.name())),
                ("p_real", serde_json::json!(e.p_real)),
                ("flights_seen", serde_json::json!(e.flights_seen)),
                ("flights_covering", serde_json::json!(e.flights_covering)),
            ] {
                d.attributes.insert(k.into(), v);
            }
        }
        defects.sort_by(|a, b| a.id.cmp(&b.id));
        all.extend(defects);
    }
    Ok(all)
}

/// Runs the subcommand.
pub fn run(args: &ConsolidateArgs) -> Result<()> {
    let params = DbscanParams {
        eps_m: args.eps_m,
        min_pts: args.min_pts,
    };
    // Check the parameters before reading anything.
    pvfleet_core::dbscan::dbscan_haversine(&[], params)?;
    let files = report_files(&args.inputs)?;
    let loaded = load(&files, args.skip_invalid)?;
    let observations: usize = loaded.reports.iter().map(|r| r.detections.len()).sum();
    let n_reports = loaded.reports.len();
    let mut sites: Vec<&str> = loaded.reports.iter().map(|r| r.site_id.as_str()).collect();
    sites.sort_unstable();
    sites.dedup();
    let title = format!("pvfleet defects: {}", sites.join(", "));
    let defects = consolidate_by_site(loaded.reports, params)?;
    if let Some(path) = &args.geojson {
        write_atomically(path, |w| {
            let mut g = GeoJsonWriter::new(w)?;
            for d in &defects {
                g.write(d)?;
            }
            g.finish()?;
            Ok(())
        })?;
    }
    if let Some(path) = &args.kml {
        write_atomically(path, |w| {
            let mut k = KmlDocWriter::new(w, &title)?;
            for d in &defects {
                k.write(d)?;
            }
            k.finish()?;
            Ok(())
        })?;
    }
    let mut extra = Vec::new();
    if loaded.duplicates > 0 {
        extra.push(format!("{} duplicate files ignored", loaded.duplicates));
    }
    if loaded.skipped > 0 {
        extra.push(format!("{} invalid files skipped", loaded.skipped));
    }
    let outputs: Vec<String> = [&args.geojson, &args.kml]
        .into_iter()
        .flatten()
        .map(|p| p.display().to_string())
        .collect();
    println!(
        "{n_reports} reports, {observations} observations, {} defects (eps {} m, min_pts {}){}{}",
        defects.len(),
        args.eps_m,
        args.min_pts,
        if extra.is_empty() {
            String::new()
        } else {
            format!("; {}", extra.join(", "))
        },
        if outputs.is_empty() {
            String::new()
        } else {
            format!(" -> {}", outputs.join(", "))
        },
    );
    Ok(())
}
