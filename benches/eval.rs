//! `cargo bench --bench eval [-- --samples N --pred P --gt G --repeat K]`: the eval pipeline on
//! two shared YCB meshes (same as `contactgen bench eval`).

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    if let Err(e) = contactgen::cli::geometry::bench_eval(&args) {
        eprintln!("bench eval: {e}");
        std::process::exit(1);
    }
}
