use clap::Parser;

#[global_allocator]
static ALLOCATOR: lkalert::cli::allocator::TensorAllocator =
    lkalert::cli::allocator::TensorAllocator;

fn main() -> std::process::ExitCode {
    lkalert::cli::allocator::tune_for_tensors();
    let cli = lkalert::cli::Cli::parse();
    match lkalert::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
