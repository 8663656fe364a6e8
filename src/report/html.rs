//! The pieces of a self-contained page: escaping, images as base64 data URIs (downscaled),
//! tables, and any JSON document as nested tables.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::Value;

/// Text made safe for HTML content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Standard base64 with padding (RFC 4648), as data URIs want it.
pub fn base64(bytes: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ABC[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// An image file as a PNG data URI, downscaled so its long side is at most `max_side` (the
/// page stays small; the full-size files are in `results/`). `None` when it cannot be decoded.
pub fn image_data_uri(path: &Path, max_side: u32) -> Option<String> {
    let img = image::open(path).ok()?;
    let img = if img.width().max(img.height()) > max_side { img.resize(max_side, max_side, image::imageops::FilterType::Triangle) } else { img };
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).ok()?;
    Some(format!("data:image/png;base64,{}", base64(&png)))
}

/// An `<img>` of `path` with a caption, or nothing when the file is missing or unreadable.
pub fn figure(path: &Path, caption: &str, max_side: u32) -> Option<String> {
    let uri = image_data_uri(path, max_side)?;
    Some(format!(r#"<figure><img src="{uri}" alt="{c}"><figcaption>{c}</figcaption></figure>"#, c = escape(caption)))
}

/// A table: header cells, then rows of already-escaped HTML cells.
pub fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = String::from("<table><thead><tr>");
    for h in header {
        let _ = write!(s, "<th>{}</th>", escape(h));
    }
    s.push_str("</tr></thead><tbody>");
    for r in rows {
        s.push_str("<tr>");
        for c in r {
            let _ = write!(s, "<td>{c}</td>");
        }
        s.push_str("</tr>");
    }
    s.push_str("</tbody></table>");
    s
}

/// A number as people read it: integers whole, others to 4 significant digits.
pub fn number(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else if v.abs() >= 1000.0 {
        format!("{v:.1}")
    } else if v.abs() >= 1.0 {
        format!("{v:.3}").trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        // Four significant digits, trailing zeros dropped: 0.523, 0.001, 0.0000123.
        let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
        let s = format!("{v:.digits$}");
        if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
    }
}

fn scalar(v: &Value) -> Option<String> {
    match v {
        Value::Null => Some("—".into()),
        Value::Bool(b) => Some(if *b { "yes" } else { "no" }.into()),
        Value::Number(n) => Some(n.as_f64().map(number).unwrap_or_else(|| n.to_string())),
        Value::String(s) => Some(escape(s)),
        // A list of plain values (per-frame numbers) reads best inline, however long.
        Value::Array(a) if a.iter().all(|x| matches!(x, Value::Number(_) | Value::String(_) | Value::Bool(_))) => {
            Some(a.iter().map(|x| scalar(x).unwrap_or_default()).collect::<Vec<_>>().join(", "))
        }
        _ => None,
    }
}

/// Any JSON as HTML: scalars inline, an object of scalars as a two-column table, an array of
/// objects as one table (the union of their keys), deeper structure under sub-headings. For
/// documents whose shape the report does not know (the analyze stage's decisions, eval's
/// scores), so new fields show up without a change here.
pub fn json_view(v: &Value, depth: usize) -> String {
    if let Some(s) = scalar(v) {
        return s;
    }
    match v {
        Value::Object(m) => {
            let mut out = String::new();
            let rows: Vec<Vec<String>> = m.iter().filter_map(|(k, x)| scalar(x).map(|s| vec![escape(k), s])).collect();
            if !rows.is_empty() {
                out.push_str(&table(&["", ""], &rows).replace("<thead><tr><th></th><th></th></tr></thead>", ""));
            }
            for (k, x) in m.iter().filter(|(_, x)| scalar(x).is_none()) {
                let h = (4 + depth).min(6);
                let _ = write!(out, "<h{h}>{}</h{h}>{}", escape(k), json_view(x, depth + 1));
            }
            out
        }
        Value::Array(a) if !a.is_empty() && a.iter().all(Value::is_object) => {
            let mut keys: Vec<String> = Vec::new();
            for x in a {
                for k in x.as_object().expect("checked").keys() {
                    if !keys.contains(k) {
                        keys.push(k.clone());
                    }
                }
            }
            let rows: Vec<Vec<String>> = a
                .iter()
                .map(|x| keys.iter().map(|k| x.get(k).map(|c| scalar(c).unwrap_or_else(|| format!("<code>{}</code>", escape(&c.to_string())))).unwrap_or_default()).collect())
                .collect();
            let header: Vec<&str> = keys.iter().map(String::as_str).collect();
            table(&header, &rows)
        }
        Value::Array(a) => {
            let mut out = String::from("<ul>");
            for x in a {
                let _ = write!(out, "<li>{}</li>", json_view(x, depth + 1));
            }
            out.push_str("</ul>");
            out
        }
        _ => unreachable!("scalars handled above"),
    }
}

/// The page around the sections: a title, a table of contents, the style sheet.
pub fn page(title: &str, subtitle: &str, sections: &[(String, String, String)]) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{t}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 0 auto; max-width: 1180px; padding: 16px 24px; color: #222; background: #fff; }}
h1 {{ margin-bottom: 4px; }} .sub {{ color: #666; margin-top: 0; line-height: 1.8; }}
h2 {{ border-bottom: 1px solid #ddd; padding-bottom: 4px; margin-top: 32px; }}
nav a {{ margin-right: 14px; }}
table {{ border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }}
td, th {{ border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }}
th {{ background: #f4f4f4; }}
figure {{ display: inline-block; margin: 4px 6px 8px 0; text-align: center; }}
figure img {{ display: block; image-rendering: auto; min-width: 160px; max-width: 100%; }}
figcaption {{ font-size: 12px; color: #555; }}
.row {{ white-space: nowrap; overflow-x: auto; }}
.plots svg {{ margin: 4px 8px 8px 0; border: 1px solid #eee; max-width: 100%; height: auto; }}
.note {{ color: #8a5a00; background: #fff6e0; padding: 6px 10px; border-radius: 4px; }}
code {{ font-size: 12px; }}
</style></head><body>
<h1>{t}</h1><p class="sub">{sub}</p>
<nav>"#,
        t = escape(title),
        sub = subtitle
    );
    for (id, heading, _) in sections {
        let _ = write!(s, r##"<a href="#{id}">{}</a>"##, escape(heading));
    }
    s.push_str("</nav>\n");
    for (id, heading, body) in sections {
        let _ = write!(s, "<section id=\"{id}\"><h2>{}</h2>\n{body}\n</section>\n", escape(heading));
    }
    s.push_str("</body></html>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_read_as_people_write_them() {
        assert_eq!(number(24.0), "24");
        assert_eq!(number(0.523_0), "0.523");
        assert_eq!(number(0.001), "0.001");
        assert_eq!(number(15.801_878), "15.802");
        assert_eq!(number(0.0), "0");
    }

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (plain, coded) in [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("fooba", "Zm9vYmE="), ("foobar", "Zm9vYmFy")] {
            assert_eq!(base64(plain.as_bytes()), coded);
        }
    }

    #[test]
    fn json_of_unknown_shape_becomes_tables() {
        let v = serde_json::json!({"blur": {"coc_px": 4.5, "reason": "a <strong> blur"}, "decisions": [{"name": "lens", "value": "fit"}, {"name": "static", "value": "off", "reason": "no motion"}]});
        let html = json_view(&v, 0);
        assert!(html.contains("<h4>blur</h4>") && html.contains("<td>4.5</td>"));
        assert!(html.contains("a &lt;strong&gt; blur"), "text is escaped");
        assert!(html.contains("<th>reason</th>") && html.contains("<td>no motion</td>"));
    }
}
