//! Support for the end-to-end tests in `tests/`: a real server (in this
//! process or as a child process) on a loopback port with a temporary sled
//! directory, and a real client.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use locus_client::{ClientError, Event, LocusClient, pb};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use nalgebra::{Isometry3, Vector3};

/// Starts a server in this process on 127.0.0.1:0 over `data_dir`.
pub async fn start_server(data_dir: &Path) -> RunningServer {
    RunningServer::start(Config::for_data_dir(data_dir))
        .await
        .expect("server starts")
}

/// A benchmark's own arguments (cargo adds `--bench`).
#[must_use]
pub fn bench_args() -> Vec<String> {
    std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect()
}

/// The server a benchmark talks to: `url` when given, else one started in
/// this process over `data_dir` (the caller stops it).
pub async fn bench_server(url: Option<String>, data_dir: &Path) -> (String, Option<RunningServer>) {
    match url {
        Some(url) => (url, None),
        None => {
            let server = start_server(data_dir).await;
            (server.url(), Some(server))
        }
    }
}

/// Registers the harness's rotorcap (binary STL, metres) as `object_type`.
pub async fn register_rotorcap(
    client: &mut LocusClient,
    object_type: &str,
) -> Result<pb::ModelInfo, ClientError> {
    client
        .register_model(
            object_type,
            sim_harness::rotorcap::rotorcap_mesh().to_stl_bytes(),
            pb::MeshFormat::Stl,
            pb::LengthUnit::Metres,
        )
        .await
}

pub async fn connect(url: &str) -> LocusClient {
    LocusClient::connect(url.to_owned())
        .await
        .expect("client connects")
}

/// A deterministic, valid event: client `c`, sequence `i`.
#[must_use]
pub fn sample_event(c: usize, i: usize) -> Event {
    let pose = Isometry3::new(
        Vector3::new(0.01 * i as f64, 0.1 * c as f64, 0.8),
        Vector3::new(0.0, 0.0, 0.001 * i as f64),
    );
    let mut e = Event::new(format!("part-{c}"), pose, pb::Action::Pick);
    e.source = format!("client-{c}/{i}");
    e
}

/// The `locus-server` process, started from this crate's copy of the binary.
pub struct ServerProcess {
    pub child: Child,
    pub addr: SocketAddr,
    /// The `/metrics` address, when the server was started with
    /// `--metrics-listen`.
    pub metrics_addr: Option<SocketAddr>,
    /// The "serving" log line (JSON).
    pub serving_line: String,
    /// Every stderr line after the "serving" one (or the "listening" one,
    /// see [`ServerProcess::start_listening`]), as it comes.
    logs: Arc<(Mutex<Vec<String>>, Condvar)>,
}

impl ServerProcess {
    /// Starts `binary` (pass `env!("CARGO_BIN_EXE_locus-server-under-test")`)
    /// on 127.0.0.1:0 and waits for its "serving" log line, which names the
    /// bound address.
    pub fn start(binary: &str, data_dir: &Path) -> Self {
        Self::start_with_args(binary, data_dir, &[])
    }

    /// [`ServerProcess::start`] with more flags.
    pub fn start_with_args(binary: &str, data_dir: &Path, extra: &[&str]) -> Self {
        Self::start_until(binary, data_dir, extra, "locus-server serving")
    }

    /// [`ServerProcess::start_with_args`], returning as soon as the port is
    /// bound, before the store is replayed (`serving_line` is then the
    /// "listening" line).
    pub fn start_listening(binary: &str, data_dir: &Path, extra: &[&str]) -> Self {
        Self::start_until(binary, data_dir, extra, "locus-server listening")
    }

    /// Starts the server and waits for the first log line that contains
    /// `needle` and names the bound address.
    fn start_until(binary: &str, data_dir: &Path, extra: &[&str], needle: &str) -> Self {
        let mut child = Command::new(binary)
            .args([
                "--listen",
                "127.0.0.1:0",
                "--log-format",
                "json",
                "--data-dir",
            ])
            .arg(data_dir)
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("server process starts");
        let stderr = child.stderr.take().expect("stderr is piped");
        let mut lines = BufReader::new(stderr).lines();
        let (addr, metrics_addr, serving_line) = loop {
            let line = lines
                .next()
                .expect("server exited before serving")
                .expect("stderr is UTF-8");
            if !line.contains(needle) {
                continue;
            }
            if let Some(addr) = json_addr(&line, "addr") {
                break (addr, json_addr(&line, "metrics_addr"), line);
            }
        };
        // Keep draining stderr so the child never blocks on a full pipe.
        let logs = Arc::new((Mutex::new(Vec::new()), Condvar::new()));
        let sink = logs.clone();
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                let (lines, changed) = &*sink;
                lines.lock().expect("log lock").push(line);
                changed.notify_all();
            }
        });
        Self {
            child,
            addr,
            metrics_addr,
            serving_line,
            logs,
        }
    }

    /// Waits, at most `timeout`, for a log line after "serving" that
    /// contains `needle`, and returns it.
    pub fn wait_for_log(&self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        let (lines, changed) = &*self.logs;
        let mut seen = lines.lock().expect("log lock");
        loop {
            if let Some(line) = seen.iter().find(|l| l.contains(needle)) {
                return line.clone();
            }
            let left = deadline.saturating_duration_since(Instant::now());
            assert!(
                !left.is_zero(),
                "no log line with {needle:?} within {timeout:?}; got {seen:#?}"
            );
            seen = changed.wait_timeout(seen, left).expect("log lock").0;
        }
    }

    /// Sends `signal` to the server.
    pub fn signal(&self, signal: nix::sys::signal::Signal) {
        let pid = nix::unistd::Pid::from_raw(i32::try_from(self.child.id()).expect("pid fits"));
        nix::sys::signal::kill(pid, signal).expect("signal sent");
    }

    /// Waits for the exit status; panics if the server runs past `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        wait_with_timeout(&mut self.child, timeout)
    }

    #[must_use]
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(mut self) -> std::process::ExitStatus {
        self.signal(nix::sys::signal::Signal::SIGTERM);
        self.wait_exit(Duration::from_secs(20))
    }

    /// SIGKILL: no chance to flush anything.
    pub fn kill9(mut self) {
        self.child.kill().expect("SIGKILL sent");
        let _ = self.child.wait();
    }
}

fn wait_with_timeout(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait().expect("wait works") {
            return status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "server did not exit within {timeout:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Finds `"{field}":123` in a JSON log line.
#[must_use]
pub fn json_u64(line: &str, field: &str) -> Option<u64> {
    let key = format!("\"{field}\":");
    let start = line.find(&key)? + key.len();
    let digits: String = line[start..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.parse().ok()
}

/// Finds `"{field}":"…"` in a JSON log line and parses it as an address.
fn json_addr(line: &str, field: &str) -> Option<SocketAddr> {
    let key = format!("\"{field}\":\"");
    let start = line.find(&key)? + key.len();
    let end = line[start..].find('"')? + start;
    line[start..end].parse().ok()
}

/// `GET path` over plain HTTP/1.1 on a fresh connection: (status, body).
pub async fn http_get(addr: SocketAddr, path: &str) -> std::io::Result<(u16, String)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(addr).await?;
    stream
        .write_all(
            format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
        )
        .await?;
    let mut response = String::new();
    stream.read_to_string(&mut response).await?;
    let bad = || std::io::Error::new(std::io::ErrorKind::InvalidData, "not an HTTP response");
    let (head, body) = response.split_once("\r\n\r\n").ok_or_else(bad)?;
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(bad)?;
    Ok((status, body.to_owned()))
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
