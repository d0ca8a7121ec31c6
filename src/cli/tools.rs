//! The tools that drive or score a service rather than run it: `demo`, `soak`, `simulate`.

use anyhow::Result;
use pvfleet::config::LogFormat;

/// Runs the service on embedded defaults with a simulated fleet (`pvfleet demo`).
pub async fn demo(args: pvfleet::tools::demo::DemoArgs) -> Result<()> {
    pvfleet::telemetry::init(LogFormat::Human, "warn");
    pvfleet::tools::demo::demo(&args).await
}

/// Soaks a running service, or replots an earlier soak's figure.
pub async fn soak(args: pvfleet::tools::soak::SoakArgs) -> Result<()> {
    if let Some(json) = &args.replot {
        let svg = pvfleet::tools::soak::replot(json)?;
        eprintln!("wrote {}", svg.display());
        return Ok(());
    }
    let s = pvfleet::tools::soak::soak(&args).await?;
    println!("{}", s.markdown_row());
    eprintln!(
        "wrote {}/soak-{}.{{json,csv,svg}}",
        args.out.display(),
        args.label
    );
    Ok(())
}

/// Flies a simulated fleet against a running service and scores its defects.
pub async fn simulate(args: pvfleet::tools::simulate::SimulateArgs) -> Result<()> {
    let s = pvfleet::tools::simulate::simulate(&args).await?;
    println!("{}", s.table());
    Ok(())
}
