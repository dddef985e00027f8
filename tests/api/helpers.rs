//! Starting the real application on an ephemeral port.

use std::net::SocketAddr;

use driftcast::config::ServeConfig;
use tokio::sync::oneshot;

pub struct TestApp {
    pub addr: SocketAddr,
    pub client: reqwest::Client,
    /// Keeps the data folder alive for the app's lifetime (never read: dropping it deletes it).
    _data_dir: tempfile::TempDir,
    shutdown: Option<oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// The app's data folder (it lives as long as the app).
    pub fn data_path(&self) -> &std::path::Path {
        self._data_dir.path()
    }

    pub async fn post_json(&self, path: &str, body: &serde_json::Value) -> reqwest::Response {
        self.client.post(self.url(path)).json(body).send().await.expect("request failed")
    }

    /// Stop the server gracefully and wait for it.
    pub async fn stop(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            server.await.expect("server task panicked").expect("server failed");
        }
    }
}

/// Spawn the app with its embedded defaults (and a temporary data folder).
pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

/// Spawn the app after adjusting its configuration.
pub async fn spawn_app_with(adjust: impl FnOnce(&mut ServeConfig)) -> TestApp {
    let data_dir = tempfile::tempdir().expect("temp dir");
    let mut config = ServeConfig::defaults();
    config.data_dir = data_dir.path().to_path_buf();
    adjust(&mut config);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = oneshot::channel::<()>();
    let server = tokio::spawn(driftcast::server::run(listener, config, async {
        let _ = rx.await;
    }));
    TestApp { addr, client: reqwest::Client::new(), _data_dir: data_dir, shutdown: Some(tx), server: Some(server) }
}

/// Which job store an app runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    /// A fresh database on the tests' throw-away PostgreSQL cluster (see `pg.rs`).
    Postgres,
}

/// Spawn the app on `backend`; `None` when that is PostgreSQL and none is installed (and
/// `DRIFTCAST_REQUIRE_POSTGRES` is not set).
pub async fn spawn_app_on(backend: Backend, adjust: impl FnOnce(&mut ServeConfig)) -> Option<TestApp> {
    let url = match backend {
        Backend::Sqlite => None,
        Backend::Postgres => Some(tokio::task::spawn_blocking(crate::pg::fresh_database).await.unwrap()?),
    };
    Some(
        spawn_app_with(|c| {
            c.database_url = url;
            adjust(c);
        })
        .await,
    )
}

/// The repository's test data folder.
pub fn test_data(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(path)
}

/// The real `driftcast` binary, started as a child process on a free loopback port.
pub struct ServerProcess {
    pub child: std::process::Child,
    pub base: String,
}

impl ServerProcess {
    /// Start `driftcast serve` with `data_dir` and extra environment, and wait until it answers.
    pub async fn start(data_dir: &std::path::Path, env: &[(&str, &str)]) -> Self {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_driftcast"));
        // In its data folder, away from the repository, as an installed binary runs.
        cmd.arg("serve")
            .current_dir(data_dir)
            .env("DRIFTCAST_ADDR", format!("127.0.0.1:{port}"))
            .env("DRIFTCAST_DATA_DIR", data_dir)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::null());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("start driftcast");
        let base = format!("http://127.0.0.1:{port}");
        let client = reqwest::Client::new();
        for _ in 0..200 {
            if client.get(format!("{base}/healthz")).send().await.is_ok() {
                return Self { child, base };
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        let _ = child.kill();
        let _ = child.wait();
        panic!("driftcast did not come up on {base}");
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// kill -9.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait for the exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let _ = std::process::Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        self.child.wait().expect("wait for driftcast")
    }

    /// SIGTERM, then wait at most `limit` for the exit status (`None`: still running; then
    /// it is killed, so a test fails instead of hanging).
    pub fn terminate_within(&mut self, limit: std::time::Duration) -> Option<std::process::ExitStatus> {
        let _ = std::process::Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        let deadline = std::time::Instant::now() + limit;
        while std::time::Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        self.kill();
        None
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A KITTI drive shipped with the tests, as the `trajectory` field of a request.
pub fn kitti_trajectory(drive: &str) -> serde_json::Value {
    let read = |suffix: &str| {
        std::fs::read_to_string(test_data(&format!("kitti-oxts/{drive}.{suffix}.txt"))).expect("shipped drive")
    };
    serde_json::json!({"format": "kitti_oxts", "data": read("oxts"), "timestamps": read("timestamps")})
}

/// Poll a job until it ends.
pub async fn wait_for_job(client: &reqwest::Client, url: &str, timeout_s: u64) -> serde_json::Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(timeout_s);
    loop {
        let job: serde_json::Value = client.get(url).send().await.unwrap().json().await.unwrap();
        if matches!(job["status"].as_str(), Some("succeeded" | "failed" | "cancelled")) {
            return job;
        }
        assert!(std::time::Instant::now() < deadline, "job did not end in {timeout_s} s: {job}");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

/// A `multipart/form-data` body of `(name, content type, bytes)` parts: its content type and bytes.
pub fn multipart(parts: &[(&str, &str, &[u8])]) -> (String, Vec<u8>) {
    let boundary = "driftcast-test-boundary-7f3a";
    let mut body = Vec::new();
    for (name, content_type, data) in parts {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n\
                 Content-Type: {content_type}\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}
