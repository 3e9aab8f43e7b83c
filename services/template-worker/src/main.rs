//! `toponet-template-worker`: one instance of one template family.

use clap::Parser;
use toponet_runtime::cli::{CommonArgs, serve};
use toponet_template_worker::{Config, run};

/// Answers part batches on toponet/eval/<template>/<worker> and announces
/// itself with the liveliness token toponet/workers/<template>/<worker>.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// The template family: singleton, pair, three, four, five, star3 or star4.
    #[arg(long)]
    template: Option<String>,
    /// Worker id (default: the session id and a counter).
    #[arg(long)]
    worker_id: Option<String>,
    /// The trained TopoNet model file.
    #[arg(long)]
    model: Option<std::path::PathBuf>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    serve(
        &args.common,
        |config: &mut Config| {
            if let Some(t) = args.template {
                config.template = t;
            }
            if let Some(w) = args.worker_id {
                config.worker_id = Some(w);
            }
            if let Some(m) = args.model {
                config.model = m;
            }
        },
        run,
    )
    .await?;
    Ok(())
}
