use clap::Parser;
use sea_serve::config::{Cli, Command};

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if matches!(cli.command, Command::Serve(_)) {
        sea_serve::server::signals::hold_hangup();
    }
    sea_serve::alloc::tune();
    // Blocking-pool threads run decode and postprocessing: a few per core keep the cores
    // busy; hundreds (tokio's default limit) only add malloc arenas and memory.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .max_blocking_threads(2 * num_cpus::get())
        .build();
    let runtime = match runtime {
        Ok(r) => r,
        Err(e) => {
            eprintln!("sea-serve: cannot start the async runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        match cli.command {
            Command::Serve(args) => sea_serve::server::run(*args).await,
            Command::Predict(args) => sea_serve::predict_cli::run(args).await,
            Command::Eval(args) => sea_serve::eval::run(args).await,
            Command::Replay(args) => sea_serve::replay::run(args).await,
            Command::Openapi => {
                print!("{}", sea_serve::api::native::openapi::document_json());
                Ok(())
            }
        }
    });
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sea-serve: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
