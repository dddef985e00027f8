//! A throw-away PostgreSQL cluster for the tests that run against both job stores.
//!
//! Started once per test process when PostgreSQL's binaries are found (`DRIFTCAST_PG_BIN`, the
//! `PATH`, or Debian's /usr/lib/postgresql/*/bin): `initdb` in a temporary folder, the server on
//! 127.0.0.1 only, each app its own fresh database. The server runs under a shell that waits on
//! a pipe from this process, so it stops and its folder is removed when the tests end, however
//! they end. Without PostgreSQL the PostgreSQL variants are skipped with a message, unless
//! `DRIFTCAST_REQUIRE_POSTGRES=1` (set by CI), which turns that into a failure.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Mutex, OnceLock};

struct Cluster {
    port: u16,
    psql: PathBuf,
    /// The shell holding the server; its stdin is the pipe whose end stops it (SIGINT to the
    /// postmaster itself: `runuser` does not pass signals on).
    _keeper: Mutex<Child>,
}

static CLUSTER: OnceLock<Option<Cluster>> = OnceLock::new();
static NEXT_DB: AtomicU32 = AtomicU32::new(0);

fn find(binary: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::env::var_os("DRIFTCAST_PG_BIN").map(PathBuf::from).into_iter().collect();
    dirs.extend(std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()));
    if let Ok(entries) = std::fs::read_dir("/usr/lib/postgresql") {
        let mut versions: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path().join("bin")).collect();
        versions.sort();
        dirs.extend(versions.into_iter().rev());
    }
    dirs.into_iter().map(|d| d.join(binary)).find(|p| p.is_file())
}

fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("{cmd:?}: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    }
}

/// `initdb` and `postgres` refuse to run as root: as root, run them as `postgres` (or `nobody`).
fn as_server_user(binary: &Path) -> Command {
    if !is_root() {
        return Command::new(binary);
    }
    let user = if run(Command::new("id").arg("-u").arg("postgres")).is_ok() { "postgres" } else { "nobody" };
    let mut cmd = Command::new("runuser");
    cmd.arg("-u").arg(user).arg("--").arg(binary);
    cmd
}

fn is_root() -> bool {
    Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.trim_ascii() == b"0")
}

fn start() -> Result<Option<Cluster>, String> {
    let (Some(initdb), Some(postgres), Some(psql)) = (find("initdb"), find("postgres"), find("psql")) else {
        return Ok(None);
    };
    let dir = std::env::temp_dir().join(format!("driftcast-pg-{}-{}", std::process::id(), uuid_like()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    if is_root() {
        let user = if run(Command::new("id").arg("-u").arg("postgres")).is_ok() { "postgres" } else { "nobody" };
        run(Command::new("chown").arg(user).arg(&dir))?;
    }
    let data = dir.join("data");
    run(as_server_user(&initdb)
        .args(["-U", "postgres", "-A", "trust", "-E", "UTF8", "--no-sync", "-D"])
        .arg(&data)
        .stdout(Stdio::null()))?;
    let port = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?.local_addr().unwrap().port();
    let server = as_server_user(&postgres);
    let program: Vec<String> = std::iter::once(server.get_program())
        .chain(server.get_args())
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let script = format!(
        "{} -D '{data}' -p {port} -k '{dir}' -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=400 \
         >'{dir}/log' 2>&1 & pid=$!; cat >/dev/null; \
         kill -INT $(head -1 '{data}/postmaster.pid'); wait $pid; rm -rf '{dir}'",
        program.iter().map(|a| format!("'{a}'")).collect::<Vec<_>>().join(" "),
        data = data.display(),
        dir = dir.display(),
    );
    let keeper = Command::new("sh")
        .arg("-c")
        .arg(script)
        .stdin(Stdio::piped())
        // Not the test harness's output: a pipe held by the server would keep a reader waiting.
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| e.to_string())?;
    let cluster = Cluster { port, psql, _keeper: Mutex::new(keeper) };
    for _ in 0..200 {
        if cluster.sql("SELECT 1").is_ok() {
            return Ok(Some(cluster));
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let log = std::fs::read_to_string(dir.join("log")).unwrap_or_default();
    Err(format!("PostgreSQL did not come up on port {port}: {log}"))
}

fn uuid_like() -> String {
    format!("{:x}", std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos())
}

impl Cluster {
    fn sql(&self, sql: &str) -> Result<(), String> {
        run(Command::new(&self.psql)
            .args(["-X", "-q", "-h", "127.0.0.1", "-U", "postgres", "-d", "postgres", "-p"])
            .arg(self.port.to_string())
            .arg("-c")
            .arg(sql)
            .stdout(Stdio::null()))
    }
}

/// A fresh, empty database on the test cluster, as a `postgres://` URL; `None` (with a message)
/// when PostgreSQL is not installed and not required.
pub fn fresh_database() -> Option<String> {
    let cluster = CLUSTER
        .get_or_init(|| match start() {
            Ok(c) => c,
            Err(e) => panic!("could not start the test PostgreSQL: {e}"),
        })
        .as_ref();
    let Some(cluster) = cluster else {
        assert!(
            std::env::var("DRIFTCAST_REQUIRE_POSTGRES").as_deref() != Ok("1"),
            "DRIFTCAST_REQUIRE_POSTGRES=1 but no PostgreSQL (initdb, postgres, psql) was found"
        );
        eprintln!("PostgreSQL not found: skipping this test's PostgreSQL variant");
        return None;
    };
    let name = format!("driftcast_{}_{}", std::process::id(), NEXT_DB.fetch_add(1, Ordering::SeqCst));
    cluster.sql(&format!("CREATE DATABASE {name}")).expect("create a test database");
    Some(format!("postgres://postgres@127.0.0.1:{}/{name}", cluster.port))
}
