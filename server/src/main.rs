//! `rovlab-server`: REST and gRPC over a durable SQLite queue of simulation runs.

use clap::Parser;
use tracing_subscriber::EnvFilter;

use rovlab_server::app::{Application, shutdown_signal};
use rovlab_server::config::{Config, Role};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let mut config = Config::parse();
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    if config.log_json {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .json()
            .init();
    } else {
        tracing_subscriber::fmt().with_env_filter(filter).init();
    }
    match config.role.take() {
        None => {
            let application = Application::build(config).await?;
            application.run(shutdown_signal()).await
        }
        Some(Role::Worker(role)) => {
            config.database = role.database;
            config.workers = role.workers;
            config.worker_name = role.name.or(config.worker_name);
            rovlab_server::app::run_worker_node(config, role.metrics_listen, shutdown_signal())
                .await
        }
        Some(Role::MigrateStore(migrate)) => {
            rovlab_server::migrate_store::run(
                &migrate.from,
                migrate.from_trace_dir.as_deref(),
                &migrate.to,
            )
            .await
        }
    }
}
