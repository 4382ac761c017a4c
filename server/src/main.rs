//! `locus-server`: the Locus gRPC service.

fn main() -> std::process::ExitCode {
    locus_server::app::main()
}
