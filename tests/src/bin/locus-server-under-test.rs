//! The `locus-server` process, built inside this crate so the end-to-end tests
//! can start, signal and kill it (`CARGO_BIN_EXE_*` only names a package's own
//! binaries). It is one call into the same code as `server/src/main.rs`.

fn main() -> std::process::ExitCode {
    locus_server::app::main()
}
