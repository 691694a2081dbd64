use clap::Parser;

mod cli;

fn main() -> std::process::ExitCode {
    quiet_wayland_probe();
    remove_temporaries_on_signal();
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// SIGINT, SIGTERM and SIGHUP remove the temporaries of the running command (output folders
/// not yet moved into place, atomic writes in progress) and exit with 130, the shell's code for
/// an interrupted command; journals need nothing, their lines are whole or absent.
fn remove_temporaries_on_signal() {
    let installed = ctrlc::set_handler(|| {
        let n = ardup_gpu::interrupt::remove_registered_for_exit();
        eprintln!("interrupted: removed {n} unfinished output(s)");
        std::process::exit(130);
    });
    if let Err(e) = installed {
        eprintln!("note: no signal handler ({e}); an interrupted run may leave temporaries");
    }
}

/// Mesa's Vulkan WSI probes libwayland, which prints "XDG_RUNTIME_DIR is invalid" about ten
/// times on headless machines. Pointing it at a private directory silences that; nothing else
/// reads it, so one empty directory per user is reused by every run instead of one per process
/// left behind in /tmp. Runs before any thread exists, so setting the variable is sound.
fn quiet_wayland_probe() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER")
        .or_else(|_| std::env::var("LOGNAME"))
        .unwrap_or_else(|_| "user".into());
    let safe: String = user
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_')
        .collect();
    let dir = std::env::temp_dir().join(format!("ardup-gpu-xdg-{safe}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}
