//! CPU time from /proc, shared by the benchmarks (`#[path = "support/cpu.rs"] mod cpu;`): the
//! machine is shared, so wall-clock rates understate what the code does per core, and every
//! benchmark prints both.

/// CPU seconds (user + system) used so far by process `pid` ("self" for this one), from
/// /proc/<pid>/stat: utime and stime, fields 14 and 15 of the line (12 and 13 after the
/// command name, which may hold spaces), in 1/100 s ticks. 0 when the process is gone.
#[allow(dead_code)] // each benchmark uses one of the two
pub fn cpu_seconds_of(pid: &str) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after_name = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<f64> = after_name.split_whitespace().map(|x| x.parse().unwrap_or(0.0)).collect();
    fields.get(11).zip(fields.get(12)).map_or(0.0, |(u, s)| (u + s) / 100.0)
}

/// CPU seconds this process has used so far.
#[allow(dead_code)]
pub fn cpu_seconds() -> f64 {
    cpu_seconds_of("self")
}
