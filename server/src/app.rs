//! The `locus-server` process: flags, logging, signals. `main.rs` is one call
//! into [`main`], so tests can run the very same process from another binary.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

use crate::config::{Config, LogFormat};

/// A stream with one item per SIGINT or SIGTERM: the first starts the
/// drain, a second ends it at once. The handlers are installed by this call,
/// not when the stream is first polled: the server logs that it is serving
/// before the gRPC loop polls it, and a SIGTERM in between would otherwise
/// kill the process with the default action instead of draining it. Call it
/// inside the runtime.
pub fn shutdown_signals() -> impl futures::Stream<Item = ()> + Send {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{Signal, SignalKind, signal};
        let listen = |kind: SignalKind, name: &'static str| {
            signal(kind)
                .inspect_err(|e| tracing::error!(error = %e, "cannot listen for {name}"))
                .ok()
        };
        async fn recv(signal: &mut Option<Signal>) {
            match signal {
                Some(s) => drop(s.recv().await),
                None => std::future::pending().await,
            }
        }
        let handlers = (
            listen(SignalKind::interrupt(), "SIGINT"),
            listen(SignalKind::terminate(), "SIGTERM"),
        );
        futures::stream::unfold(handlers, |(mut int, mut term)| async move {
            let name = tokio::select! {
                () = recv(&mut int) => "SIGINT",
                () = recv(&mut term) => "SIGTERM",
            };
            tracing::info!(signal = name, "{name} received");
            Some(((), (int, term)))
        })
    }
    #[cfg(not(unix))]
    {
        futures::stream::unfold((), |()| async {
            let _ = tokio::signal::ctrl_c().await;
            tracing::info!("Ctrl-C received");
            Some(((), ()))
        })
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

/// Parses the command line, serves until SIGINT/SIGTERM, and exits 0 once
/// the store is flushed (after a drain, its deadline, or a second signal).
pub fn main() -> ExitCode {
    let config = Config::parse();
    init_tracing(config.log_format);
    // The heap's free pages go back every so often (see `malloc`).
    let trimming = crate::malloc::spawn_trimmer(config.malloc_trim_every);
    tracing::debug!(
        trimming,
        every_s = config.malloc_trim_every.as_secs_f64(),
        "malloc trim"
    );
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
        let shutdown = shutdown_signals();
        let listener = tokio::net::TcpListener::bind(config.listen)
            .await
            .map_err(|source| crate::service::ServeError::Bind {
                addr: config.listen,
                source,
            })?;
        crate::service::serve(config, listener, shutdown).await
    });
    // The store is flushed by now. Connections cut at the drain deadline
    // may leave tasks (a Locate on the blocking pool): do not wait for them.
    runtime.shutdown_background();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "locus-server failed");
            eprintln!("locus-server: {e}");
            ExitCode::FAILURE
        }
    }
}
