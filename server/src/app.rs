//! The `locus-server` process: flags, logging, signals. `main.rs` is one call
//! into [`main`], so tests can run the very same process from another binary.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

use crate::config::{Config, LogFormat};

/// A future that resolves on SIGINT or SIGTERM. The handlers are installed
/// by this call, not when the future is first polled: the server logs that it
/// is serving before the gRPC loop polls its shutdown future, and a SIGTERM
/// in between would otherwise kill the process with the default action
/// instead of draining it. Call it inside the runtime.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let listen = |kind: SignalKind, name: &'static str| {
            signal(kind)
                .inspect_err(|e| tracing::error!(error = %e, "cannot listen for {name}"))
                .ok()
        };
        let mut sigint = listen(SignalKind::interrupt(), "SIGINT");
        let mut sigterm = listen(SignalKind::terminate(), "SIGTERM");
        async move {
            let int = async {
                match &mut sigint {
                    Some(s) => drop(s.recv().await),
                    None => std::future::pending().await,
                }
            };
            let term = async {
                match &mut sigterm {
                    Some(s) => drop(s.recv().await),
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                () = int => tracing::info!("SIGINT: shutting down"),
                () = term => tracing::info!("SIGTERM: shutting down"),
            }
        }
    }
    #[cfg(not(unix))]
    async {
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("Ctrl-C: shutting down");
    }
}

fn init_tracing(format: LogFormat) {
    let filter = EnvFilter::try_from_env("LOCUS_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    // Colour only on a terminal: container logs and files get plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// Parses the command line, serves until SIGINT/SIGTERM, and exits 0 after a
/// clean shutdown.
pub fn main() -> ExitCode {
    let config = Config::parse();
    init_tracing(config.log_format);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("locus-server: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        let shutdown = shutdown_signal();
        let listener = tokio::net::TcpListener::bind(config.listen)
            .await
            .map_err(|source| crate::service::ServeError::Bind {
                addr: config.listen,
                source,
            })?;
        crate::service::serve(config, listener, shutdown).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "locus-server failed");
            eprintln!("locus-server: {e}");
            ExitCode::FAILURE
        }
    }
}
