use clap::Parser;
use sea_serve::config::{Cli, Command};

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(args) => sea_serve::server::run(args).await,
        Command::Predict(args) => sea_serve::predict_cli::run(args).await,
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sea-serve: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
