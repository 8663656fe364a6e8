//! The run report in a real browser: a smoke run of the bundled demo, scored, its report
//! rendered by headless Chromium. The screenshot must not be blank and every image on the page
//! must have loaded.
//!
//! Chromium is Debian's `chromium` package (`.ci/run` installs it). Without it the test says so
//! and passes, unless `D2RF_REQUIRE_BROWSER` is set (CI sets it), when a missing browser fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn d2rf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d2rf")).args(args).output().expect("the binary runs")
}

/// `$D2RF_CHROMIUM`, else `chromium` or `chromium-browser` on the PATH.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("D2RF_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).flat_map(|d| ["chromium", "chromium-browser"].map(|n| d.join(n))).find(|p| p.is_file())
}

fn headless(browser: &Path, extra: &[&str], page: &Path) -> Output {
    let url = format!("file://{}", page.display());
    let mut args = vec!["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1200,2000"];
    args.extend_from_slice(extra);
    args.push(&url);
    Command::new(browser).args(&args).output().expect("chromium starts")
}

/// Standard base64 (padding allowed), for checking the page's data URIs independently.
fn decode_base64(s: &str) -> Option<Vec<u8>> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let bytes = s.trim_end_matches('=').as_bytes();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let v: Vec<u8> = chunk.iter().map(|c| val(*c)).collect::<Option<_>>()?;
        let n = v.iter().enumerate().fold(0u32, |n, (i, x)| n | (u32::from(*x) << (18 - 6 * i)));
        out.extend(n.to_be_bytes()[1..v.len()].iter());
    }
    Some(out)
}

/// Every `src="data:…;base64,…"` in a page.
fn data_uris(html: &str) -> Vec<(String, String)> {
    html.split("src=\"data:").skip(1).filter_map(|rest| {
        let uri = &rest[..rest.find('"')?];
        let (mime, b64) = uri.split_once(";base64,")?;
        Some((mime.to_string(), b64.to_string()))
    }).collect()
}

#[test]
fn the_report_renders_in_a_browser_with_every_image_loaded() {
    let Some(browser) = chromium() else {
        if std::env::var_os("D2RF_REQUIRE_BROWSER").is_some() {
            panic!("D2RF_REQUIRE_BROWSER is set but no chromium was found (apt-get install chromium, or set D2RF_CHROMIUM)");
        }
        println!("SKIPPED the_report_renders_in_a_browser_with_every_image_loaded: no chromium on the PATH (apt-get install chromium; D2RF_REQUIRE_BROWSER=1 makes this a failure)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let ws = tmp.path().join("demo");
    let ws_s = ws.to_str().unwrap();
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo");
    let o = d2rf(&["pipeline", "run", demo.join("video.mp4").to_str().unwrap(), "-w", ws_s, "--preset", "smoke", "--poses", demo.join("transforms.json").to_str().unwrap(), "--set", "render.video_frames=4"]);
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(out.lines().last(), Some(format!("report:  {ws_s}/results/report.html").as_str()), "{out}");
    assert!(ws.join("results/report.html").is_file(), "the run writes its report into results/");
    // Scored: the report gains its evaluation section.
    let o = d2rf(&["eval", "-w", ws_s, "--gt", demo.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(ws.join("eval/metrics.json").is_file());
    let page = tmp.path().join("report.html");
    let o = d2rf(&["report", "-w", ws_s, "--out", page.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let sections: Vec<&str> = v["sections"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    for s in ["Input frames and sharp renders", "Videos", "Cameras and sparse points", "Depth, flow and motion masks", "Training", "Evaluation", "Stages: times and cache"] {
        assert!(sections.contains(&s), "section {s} missing: {sections:?}");
    }
    let html = std::fs::read_to_string(&page).unwrap();
    for attr in ["src=\"http", "href=\"http", "url(http", "@import"] {
        assert!(!html.contains(attr), "nothing is loaded from the network ({attr})");
    }
    assert!(!html.contains("<script"), "the page runs no script");
    assert!(html.matches("<svg").count() >= 4, "camera plot, loss, PSNR and stage-time plots are inline SVG");

    // Every inline image decodes on its own.
    let uris = data_uris(&html);
    assert!(uris.len() >= 20, "{} images", uris.len());
    for (mime, b64) in &uris {
        let bytes = decode_base64(b64).unwrap_or_else(|| panic!("a {mime} data URI is not base64"));
        if mime == "image/png" {
            let img = image::load_from_memory(&bytes).expect("an inline PNG decodes");
            assert!(img.width() > 0 && img.height() > 0);
        }
    }

    // The browser agrees: a probe script (added to a copy, the report itself has none) lists each
    // image's load state in the DOM that --dump-dom prints.
    let probe = tmp.path().join("probe.html");
    let script = r#"<script>window.addEventListener('load', () => { const bad = [...document.images].filter(i => !i.complete || i.naturalWidth === 0).length; const p = document.createElement('pre'); p.id = 'probe'; p.textContent = 'images=' + document.images.length + ' broken=' + bad; document.body.appendChild(p); });</script></body>"#;
    std::fs::write(&probe, html.replace("</body>", script)).unwrap();
    let o = headless(&browser, &["--dump-dom", "--virtual-time-budget=10000"], &probe);
    let dom = String::from_utf8_lossy(&o.stdout);
    let line = dom.lines().find(|l| l.contains("id=\"probe\"")).unwrap_or_else(|| panic!("the probe did not run: {}", String::from_utf8_lossy(&o.stderr)));
    assert!(line.contains(&format!("images={} broken=0", uris.len())), "{line}");

    // The screenshot is a picture, not a blank page.
    let shot = tmp.path().join("shot.png");
    let o = headless(&browser, &[&format!("--screenshot={}", shot.display())], &page);
    assert!(shot.is_file(), "no screenshot: {}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&shot).unwrap().to_luma8();
    let n = (img.width() * img.height()) as f64;
    let mean = img.pixels().map(|p| f64::from(p[0])).sum::<f64>() / n;
    let var = img.pixels().map(|p| (f64::from(p[0]) - mean).powi(2)).sum::<f64>() / n;
    // A white page is 0; text alone gives a few hundred; the inline images add far more.
    assert!(var > 300.0, "the screenshot looks blank: luminance variance {var:.1}");
    let dark = img.pixels().filter(|p| p[0] < 128).count() as f64 / n;
    assert!(dark > 0.02, "too little ink: {:.3} of the pixels are dark", dark);
}
