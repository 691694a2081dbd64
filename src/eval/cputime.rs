//! Process CPU time (all threads, user + system) where the OS reports it. On lavapipe the GPU
//! is CPU threads of this process, so CPU time measures the work even when other jobs share the
//! cores and stretch the wall clock.

/// Seconds of CPU this process has used, or None off Linux or when /proc is unreadable.
pub fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) start at state, field 3.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15, i.e. 11 and 12 after state.
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    // USER_HZ is 100 on every Linux ABI in use.
    Some((utime + stime) / 100.0)
}
