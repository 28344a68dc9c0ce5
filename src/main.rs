use clap::Parser;

fn main() {
    let cli = gsd::cli::Cli::parse();
    if let Err(e) = gsd::cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
