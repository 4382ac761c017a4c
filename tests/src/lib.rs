//! Support for the end-to-end tests in `tests/`: a real server (in this
//! process or as a child process) on a loopback port with a temporary sled
//! directory, and a real client.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use locus_client::{Event, LocusClient, pb};
use locus_server::config::Config;
use locus_server::service::RunningServer;
use nalgebra::{Isometry3, Vector3};

/// Starts a server in this process on 127.0.0.1:0 over `data_dir`.
pub async fn start_server(data_dir: &Path) -> RunningServer {
    RunningServer::start(Config::for_data_dir(data_dir))
        .await
        .expect("server starts")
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
}

impl ServerProcess {
    /// Starts `binary` (pass `env!("CARGO_BIN_EXE_locus-server-under-test")`)
    /// on 127.0.0.1:0 and waits for its "serving" log line, which names the
    /// bound address.
    pub fn start(binary: &str, data_dir: &Path) -> Self {
        let mut child = Command::new(binary)
            .args([
                "--listen",
                "127.0.0.1:0",
                "--log-format",
                "json",
                "--data-dir",
            ])
            .arg(data_dir)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("server process starts");
        let stderr = child.stderr.take().expect("stderr is piped");
        let mut lines = BufReader::new(stderr).lines();
        let addr = loop {
            let line = lines
                .next()
                .expect("server exited before serving")
                .expect("stderr is UTF-8");
            let Ok(json) = serde_json_line(&line) else {
                continue;
            };
            if let Some(addr) = json {
                break addr;
            }
        };
        // Keep draining stderr so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        Self { child, addr }
    }

    #[must_use]
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(mut self) -> std::process::ExitStatus {
        let pid = nix::unistd::Pid::from_raw(i32::try_from(self.child.id()).expect("pid fits"));
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("SIGTERM sent");
        wait_with_timeout(&mut self.child, Duration::from_secs(20))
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

/// Finds `"addr":"…"` in a JSON log line whose message is the serving line.
fn serde_json_line(line: &str) -> Result<Option<SocketAddr>, ()> {
    if !line.contains("locus-server serving") {
        return Ok(None);
    }
    let key = "\"addr\":\"";
    let start = line.find(key).ok_or(())? + key.len();
    let end = line[start..].find('"').ok_or(())? + start;
    line[start..end].parse().map(Some).map_err(|_| ())
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
