//! The `contactgen` command line; all work happens in the library ([`contactgen::cli`]).

/// Large buffers on transparent huge pages (`contactgen::alloc`; `CONTACTGEN_NO_HUGEPAGES=1`
/// turns it off).
#[global_allocator]
static ALLOC: contactgen::alloc::HugePageAlloc = contactgen::alloc::HugePageAlloc;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match contactgen::cli::run(&args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("contactgen: error: {e}");
            std::process::exit(match e {
                contactgen::Error::Usage(_) => 2,
                _ => 1,
            });
        }
    }
}
