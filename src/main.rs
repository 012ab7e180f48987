//! The `svdeblur` binary: parse the command line and hand over to [`svdeblur::cli`].

fn main() -> std::process::ExitCode {
    svdeblur::cli::main()
}
