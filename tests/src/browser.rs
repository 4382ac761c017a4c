//! Headless Chromium (Debian's `chromium` package) for the web view's
//! browser test and bench: load a page, let its scripts run, and read the
//! DOM or save a screenshot.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// How long one Chromium run may take before it is killed.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(90);

/// The Chromium binary: `$LOCUS_CHROMIUM`, else `chromium` or
/// `chromium-browser` on the PATH.
#[must_use]
pub fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("LOCUS_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| ["chromium", "chromium-browser"].map(|name| dir.join(name)))
        .find(|p| p.is_file())
}

/// Whether a missing browser fails the test (`LOCUS_REQUIRE_BROWSER=1`, as
/// `.ci/run` sets) instead of skipping it.
#[must_use]
pub fn required() -> bool {
    std::env::var("LOCUS_REQUIRE_BROWSER").is_ok_and(|v| v == "1")
}

/// Runs Chromium headless on `url` with `extra` flags and returns its stdout.
/// The flags keep it off the network (the machine's is closed) and out of
/// the user's profile; `budget_ms` of virtual time lets the page's scripts
/// and fetches finish before the DOM is dumped or the screenshot taken.
pub fn run(binary: &Path, url: &str, budget_ms: u32, extra: &[String]) -> String {
    let profile = tempfile_dir();
    let mut child = Command::new(binary)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--virtual-time-budget={budget_ms}"))
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromium starts");
    let mut stdout = child.stdout.take().expect("stdout is piped");
    let reader = std::thread::spawn(move || {
        let mut out = String::new();
        let _ = std::io::Read::read_to_string(&mut stdout, &mut out);
        out
    });
    let deadline = Instant::now() + RUN_TIMEOUT;
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait works") {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium ran past {RUN_TIMEOUT:?} on {url}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = reader.join().expect("reader thread");
    let _ = std::fs::remove_dir_all(&profile);
    assert!(status.success(), "chromium failed on {url}: {status}");
    out
}

/// The DOM of `url` once its scripts have run.
pub fn dump_dom(binary: &Path, url: &str, budget_ms: u32) -> String {
    run(binary, url, budget_ms, &["--dump-dom".to_owned()])
}

/// A PNG of `url` at `width` × `height` pixels, saved to `png`.
pub fn screenshot(binary: &Path, url: &str, budget_ms: u32, png: &Path, width: u32, height: u32) {
    run(
        binary,
        url,
        budget_ms,
        &[
            format!("--screenshot={}", png.display()),
            format!("--window-size={width},{height}"),
        ],
    );
    assert!(png.is_file(), "no screenshot at {}", png.display());
}

/// A fresh, empty profile directory.
fn tempfile_dir() -> PathBuf {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("locus-chromium-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("profile dir");
    dir
}

/// Counts the elements whose opening tag contains `needle` (e.g.
/// `class="slot"`).
#[must_use]
pub fn count(dom: &str, needle: &str) -> usize {
    dom.matches(needle).count()
}

/// The value of `attribute` in the first tag that contains `needle`.
#[must_use]
pub fn attribute<'a>(dom: &'a str, needle: &str, attribute: &str) -> Option<&'a str> {
    let at = dom.find(needle)?;
    let tag_start = dom[..at].rfind('<')?;
    let tag_end = at + dom[at..].find('>')?;
    let tag = &dom[tag_start..tag_end];
    let key = format!("{attribute}=\"");
    let start = tag.find(&key)? + key.len();
    let len = tag[start..].find('"')?;
    Some(&tag[start..start + len])
}
