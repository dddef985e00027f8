//! The driftcast binary: parse the command line, then serve (or run a one-shot command).

use std::io::Write;

use clap::Parser;
use driftcast::cli::{run_healthcheck, run_predict, run_validate, Cli, Command};
use driftcast::config::{LogFormat, ServeConfig};

/// mimalloc returns the pages a burst of large requests freed to the system within seconds;
/// glibc's malloc kept them (RSS stayed at ~280 MB after the hostile-bag attack, against an 18 MB
/// plateau: docs/deploy.md, "Measured under attack (issue 28)"). `memory` says how it is tuned.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// What the allocators keep after a burst, and how they are made to give it back.
///
/// After a calibration attack the live heap was 1.9 MiB while RSS stayed at 145 MiB (a counting
/// allocator measured both): the rest was free memory the allocators kept. Four things kept it:
/// transparent huge pages (mimalloc asks for them; a partly used 2 MiB page stays resident), the
/// free pages each thread keeps for reuse, purges that mimalloc performs only when some thread
/// happens to collect, and glibc's arenas, which the C libraries (zstd, SQLite) allocate from.
/// So: no huge pages (the crate's `no_thp` feature), no kept free pages, glibc with a fixed mmap
/// threshold and two arenas, a thread that forces both allocators' purges once a second, idle
/// workers that collect their own heap, and blocking threads that exit after two idle seconds
/// (their pages return when they do). docs/deploy.md, "Measured under attack (issue 28)".
mod memory {
    use libmimalloc_sys::{mi_collect, mi_option_get, mi_option_set, mi_option_t};
    use std::time::Duration;

    // mimalloc 3's option numbers (include/mimalloc.h, `mi_option_e`); the Rust bindings name
    // only the version 2 ones. `tune` checks each against its documented default first.
    const GENERIC_COLLECT: (mi_option_t, std::ffi::c_long) = (34, 10_000);
    const PAGE_FULL_RETAIN: (mi_option_t, std::ffi::c_long) = (36, 2);

    /// How long an idle blocking thread (calibrations, bags, the store) waits for work before it
    /// exits and its allocator pages go back.
    pub const BLOCKING_KEEP_ALIVE: Duration = Duration::from_secs(2);
    const PURGE_PERIOD: Duration = Duration::from_secs(1);

    /// Sets mimalloc's retention options; call before the runtime starts.
    pub fn tune() {
        // glibc, for the C libraries: a fixed mmap threshold (glibc raises it after each large
        // free, and a large block then lives in an arena whose top `malloc_trim` does not give
        // back), trimming from 128 KiB, and two arenas, not eight per core. Measured after the
        // bag attack: six arenas held 14 MiB with `malloc_trim` alone, none with these.
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        for (parameter, value) in
            [(libc::M_MMAP_THRESHOLD, 128 << 10), (libc::M_TRIM_THRESHOLD, 128 << 10), (libc::M_ARENA_MAX, 2)]
        {
            // SAFETY: `mallopt` only sets a parameter (under the arenas' locks).
            if unsafe { libc::mallopt(parameter, value) } != 1 {
                tracing::warn!(parameter, value, "glibc refused a malloc parameter; left as it is");
            }
        }
        // Keep no free page per size class, and collect every 1,000 slow-path allocations, not
        // 10,000, so a thread that did a large request gives its pages back while it works on.
        for ((option, default), value) in [(PAGE_FULL_RETAIN, 0), (GENERIC_COLLECT, 1_000)] {
            // SAFETY: plain getters and setters of the C library's options.
            unsafe {
                if mi_option_get(option) == default {
                    mi_option_set(option, value);
                } else {
                    tracing::warn!(option, "mimalloc option is not where version 3 has it; left as it is");
                }
            }
        }
    }

    /// For the runtime's `on_thread_park`: a worker that goes idle collects its own heap (the
    /// request bodies it received, freed by the blocking thread that parsed them), at most once
    /// a second so that a busy worker, which parks between every few messages, pays nothing.
    pub fn collect_when_idle() {
        thread_local! {
            static LAST: std::cell::Cell<Option<std::time::Instant>> = const { std::cell::Cell::new(None) };
        }
        let now = std::time::Instant::now();
        if LAST.get().is_some_and(|last| now.duration_since(last) < PURGE_PERIOD) {
            return;
        }
        LAST.set(Some(now));
        // SAFETY: collects the calling thread's own heap.
        unsafe { mi_collect(true) };
    }

    /// Starts the thread that makes the allocators perform the purges they have scheduled:
    /// mimalloc's, and glibc's for the C libraries that call `malloc` themselves (zstd for a
    /// bag's chunks, SQLite): after the hostile-bag attack seven glibc arenas held 17 MiB.
    pub fn spawn_purger() {
        let spawned = std::thread::Builder::new().name("driftcast-purge".into()).spawn(|| loop {
            std::thread::sleep(PURGE_PERIOD);
            // SAFETY: collects this thread's (tiny) heap and forces the process-wide arena purge;
            // `malloc_trim` gives glibc's free pages back, in every arena.
            unsafe {
                mi_collect(true);
                #[cfg(all(target_os = "linux", target_env = "gnu"))]
                libc::malloc_trim(0);
            }
        });
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "no allocator purge thread; freed memory returns more slowly");
        }
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // Not locked here: `serve` logs to stdout from other threads.
    let mut out = StdoutOrClosed::new(std::io::stdout());
    let result = match cli.command {
        None => serve(cli.serve),
        Some(Command::Serve(config)) => serve(config),
        Some(Command::Predict(args)) => run_predict(args, &mut out),
        Some(Command::Validate(args)) => run_validate(args, &mut out),
        Some(Command::Calibrate(args)) => driftcast::cli::run_calibrate(args, &mut out),
        Some(Command::Evaluate(args)) => driftcast::cli::run_evaluate(args, &mut out),
        Some(Command::Outages(args)) => driftcast::cli::run_outages(args, &mut out),
        Some(Command::Healthcheck(args)) => run_healthcheck(&args),
        Some(Command::Replay(args)) => driftcast::cli::replay::run_replay(args),
        Some(Command::Openapi) => serde_json::to_string_pretty(&driftcast::api::openapi())
            .map_err(|e| e.to_string())
            .and_then(|s| writeln!(out, "{s}").map_err(|e| e.to_string())),
    };
    // The reader left (`driftcast predict … | head`): it has what it wanted, which is no error.
    if out.closed {
        return std::process::ExitCode::SUCCESS;
    }
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("driftcast: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Standard output that remembers whether its reader closed the pipe: then the command's
/// error is that of a write nobody reads, and the command ends quietly, as Unix tools do.
struct StdoutOrClosed<W> {
    inner: W,
    closed: bool,
}

impl<W: Write> StdoutOrClosed<W> {
    fn new(inner: W) -> Self {
        Self { inner, closed: false }
    }

    fn note<T>(&mut self, result: std::io::Result<T>) -> std::io::Result<T> {
        if matches!(&result, Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe) {
            self.closed = true;
        }
        result
    }
}

impl<W: Write> Write for StdoutOrClosed<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let result = self.inner.write(buf);
        self.note(result)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let result = self.inner.flush();
        self.note(result)
    }
}

fn serve(config: ServeConfig) -> Result<(), String> {
    init_logging(config.log_format);
    memory::tune();
    memory::spawn_purger();
    // A job's Monte Carlo runs on rayon's global pool: at the compute priority, like the long
    // work of requests (api/compute.rs), so that probes and streams go first.
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .start_handler(|_| driftcast::api::compute::lower_this_threads_priority())
        .build_global()
    {
        tracing::warn!(error = %e, "the Monte Carlo pool keeps the default priority");
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_keep_alive(memory::BLOCKING_KEEP_ALIVE)
        .on_thread_park(memory::collect_when_idle)
        .build()
        .map_err(|e| e.to_string())?;
    // `run` drains within the deadline less a second; the runtime gets the rest to wind down
    // (it would otherwise wait for blocking tasks, such as a job mid-segment, indefinitely).
    let deadline = std::time::Duration::from_secs(config.shutdown_deadline_s);
    let wind_down = deadline.saturating_sub(driftcast::server::drain_budget(config.shutdown_deadline_s));
    let result = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .map_err(|e| format!("cannot listen on {}: {e}", config.addr))?;
        tracing::info!(addr = %listener.local_addr().map_err(|e| e.to_string())?, "driftcast listening");
        driftcast::server::run(listener, config, driftcast::server::shutdown_signal()).await.map_err(|e| e.to_string())
    });
    runtime.shutdown_timeout(wind_down);
    result
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info"));
    // Colour codes only for a terminal: a log written to a file or a pipe stays plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stdout());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi);
    match format {
        LogFormat::Json => builder.json().init(),
        LogFormat::Pretty => builder.init(),
    }
}
