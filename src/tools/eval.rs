//! `pvfleet eval`: the paper's evaluations on simulated flights (`pvfleet_sim::eval`),
//! with a progress bar, written where people read them: the markdown on stdout and, with
//! `--write-docs`, into docs/EVALUATION.md between its `eval:begin` and `eval:end` markers,
//! with the eps-sweep plot (SVG) and CSV beside it.

use anyhow::{bail, Context};
use pvfleet_sim::eval::{run, EvalConfig};
use std::path::{Path, PathBuf};

/// The markers of the generated section in docs/EVALUATION.md.
pub const BEGIN: &str = "<!-- eval:begin (pvfleet eval --write-docs) -->";
/// See [`BEGIN`].
pub const END: &str = "<!-- eval:end -->";

/// The simulated plant and fleet, as `pvfleet eval` and `pvfleet simulate` take them.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    /// Modules of the simulated plant (10,000 ≈ 5 MW).
    #[arg(long, default_value_t = 10_000)]
    pub modules: usize,
    /// UAVs of the fleet.
    #[arg(long, default_value_t = 3)]
    pub uavs: usize,
    /// Flights per UAV (a week apart).
    #[arg(long, default_value_t = 2)]
    pub flights: usize,
    /// Seed of the simulation.
    #[arg(long, default_value_t = 2025)]
    pub seed: u64,
}

impl FleetArgs {
    /// Refuses a plant smaller than one table or a fleet that flies nothing.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.modules < 52 || self.uavs == 0 || self.flights == 0 {
            bail!("--modules must be at least 52 (one table), --uavs and --flights at least 1");
        }
        Ok(())
    }

    /// The simulation configuration these arguments ask for.
    pub fn config(&self) -> EvalConfig {
        EvalConfig {
            modules: self.modules,
            uavs: self.uavs,
            flights_per_uav: self.flights,
            seed: self.seed,
            ..Default::default()
        }
    }
}

/// What `pvfleet eval` was asked.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The plant and fleet.
    #[command(flatten)]
    pub fleet: FleetArgs,
    /// Directory for the CSV, the SVG plot and the plant's module layout (GeoJSON).
    #[arg(long, default_value = "target/eval")]
    pub out: PathBuf,
    /// Also write the tables into docs/EVALUATION.md and the plot into docs/img/.
    #[arg(long)]
    pub write_docs: bool,
}

/// Replaces the text between the markers of `doc` with `section`.
pub fn splice(doc: &str, section: &str) -> anyhow::Result<String> {
    let (Some(b), Some(e)) = (doc.find(BEGIN), doc.find(END)) else {
        bail!("docs/EVALUATION.md has no `{BEGIN}` … `{END}` section to replace");
    };
    if e < b {
        bail!("docs/EVALUATION.md's eval markers are out of order");
    }
    Ok(format!("{}{BEGIN}\n{section}\n{}", &doc[..b], &doc[e..]))
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("while creating {}", dir.display()))?;
    }
    // Whole files only: write beside, then rename.
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("while writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("while writing {}", path.display()))
}

/// The generated section of docs/EVALUATION.md.
pub fn section(args: &EvalArgs, markdown: &str) -> String {
    let command = format!(
        "pvfleet eval --modules {} --uavs {} --flights {} --seed {}",
        args.fleet.modules, args.fleet.uavs, args.fleet.flights, args.fleet.seed
    );
    format!(
        "Made by `cargo run --release -- eval --write-docs` (`{command}`).\n\n{markdown}\n\
         ![eps sweep with RTK](img/eps-sweep.svg)\n\n\
         ![eps sweep without RTK](img/eps-sweep-no-rtk.svg)\n\n\
         The sweep's numbers: `docs/eval/eps-sweep.csv`.\n"
    )
}

/// Runs the evaluation and writes its outputs.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    args.fleet.check()?;
    let cfg = args.fleet.config();
    let total = (2 * args.fleet.uavs * args.fleet.flights + 5) as u64;
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} simulating flights {bar:30} {pos}/{len} {msg} ({elapsed})",
        )
        .expect("a valid template"),
    );
    let t = std::time::Instant::now();
    let out = run(&cfg, &mut |m| {
        bar.inc(1);
        bar.set_message(m.to_string());
    });
    bar.finish_and_clear();
    let section = section(args, &out.markdown);
    eprintln!("simulated and scored in {:.2} s", t.elapsed().as_secs_f64());
    write(&args.out.join("eps-sweep.csv"), &out.eps_csv)?;
    write(&args.out.join("eps-sweep.svg"), &out.eps_svg)?;
    write(&args.out.join("eps-sweep-no-rtk.svg"), &out.eps_gnss_svg)?;
    write(&args.out.join("plant-layout.geojson"), &out.layout_geojson)?;
    write(&args.out.join("evaluation.md"), &section)?;
    if args.write_docs {
        let doc_path = Path::new("docs/EVALUATION.md");
        let doc = std::fs::read_to_string(doc_path)
            .context("while reading docs/EVALUATION.md (run from the repository root)")?;
        write(doc_path, &splice(&doc, &section)?)?;
        write(Path::new("docs/img/eps-sweep.svg"), &out.eps_svg)?;
        write(
            Path::new("docs/img/eps-sweep-no-rtk.svg"),
            &out.eps_gnss_svg,
        )?;
        write(Path::new("docs/eval/eps-sweep.csv"), &out.eps_csv)?;
    }
    println!("{section}");
    eprintln!(
        "wrote {}/{{eps-sweep.csv,eps-sweep.svg,eps-sweep-no-rtk.svg,plant-layout.geojson,evaluation.md}}{}",
        args.out.display(),
        if args.write_docs {
            " and docs/EVALUATION.md, docs/img/eps-sweep*.svg, docs/eval/eps-sweep.csv"
        } else {
            ""
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_section_between_the_markers_is_replaced() {
        let doc = format!("# E\nintro\n{BEGIN}\nold\n{END}\ntail\n");
        let new = splice(&doc, "new table").unwrap();
        assert_eq!(
            new,
            format!("# E\nintro\n{BEGIN}\nnew table\n{END}\ntail\n")
        );
        assert!(splice("# no markers", "x").is_err());
        assert!(splice(&format!("{END}{BEGIN}"), "x").is_err());
    }

    #[test]
    fn the_committed_evaluation_matches_the_code() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            args: EvalArgs,
        }
        let args = Cli::parse_from(["eval"]).args;
        let out = run(&args.fleet.config(), &mut |_| {});
        let doc = include_str!("../../docs/EVALUATION.md");
        let want = splice(doc, &section(&args, &out.markdown)).unwrap();
        assert!(
            doc == want,
            "docs/EVALUATION.md is stale: run `cargo run --release -- eval --write-docs`"
        );
        assert_eq!(include_str!("../../docs/img/eps-sweep.svg"), out.eps_svg);
    }
}
