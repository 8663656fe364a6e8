//! The input frames beside the sharp renders, and the videos' stills.

use std::fmt::Write as _;

use super::{pngs, spread};
use crate::report::html::{escape, figure};
use crate::report::{Sources, THUMB};

pub(super) fn renders(src: &Sources) -> Option<String> {
    let render = src.artifact("render")?;
    let frames = src.artifact("frames");
    let names = spread(&pngs(&render.join("renders")), 4);
    if names.is_empty() {
        return None;
    }
    let mut body = String::from("<p>The defocused input frame, the sharp render at its camera (the blur kernel off), the render's depth, and the static and dynamic fields' parts.</p>");
    for name in &names {
        body.push_str(r#"<div class="row">"#);
        let cells = [
            (frames.as_ref().map(|f| f.join("frames").join(name)), format!("input {name}")),
            (Some(render.join("renders").join(name)), "sharp render".to_string()),
            (Some(render.join("depth").join(name)), "depth".to_string()),
            (Some(render.join("static").join(name)), "static".to_string()),
            (Some(render.join("dynamic").join(name)), "dynamic".to_string()),
        ];
        for (path, caption) in cells {
            if let Some(f) = path.and_then(|p| figure(&p, &caption, THUMB)) {
                body.push_str(&f);
            }
        }
        body.push_str("</div>");
    }
    Some(body)
}

pub(super) fn videos(src: &Sources) -> Option<String> {
    let render = src.artifact("render")?;
    let mut body = String::new();
    let mut links = Vec::new();
    for (file, frames, about) in [("spiral.mp4", "spiral_frames", "a spiral around the mean camera at a fixed time"), ("time_sweep.mp4", "time_sweep_frames", "the middle camera over the clip's time")] {
        let target = if render.join(file).exists() { Some(file) } else if render.join(frames).is_dir() { Some(frames) } else { None };
        let Some(target) = target else { continue };
        let href = crate::results::relative_to(&src.page_dir, &src.results_dir.join(target));
        links.push(format!(r#"<li><a href="{h}">{t}</a>: {about}</li>"#, h = escape(&href.display().to_string()), t = escape(target)));
        let stills = spread(&pngs(&render.join(frames)), 6);
        if !stills.is_empty() {
            let _ = write!(body, r#"<p>{}:</p><div class="row">"#, escape(file));
            for s in stills {
                if let Some(f) = figure(&render.join(frames).join(&s), &s, 200) {
                    body.push_str(&f);
                }
            }
            body.push_str("</div>");
        }
    }
    if links.is_empty() {
        return None;
    }
    Some(format!("<ul>{}</ul>{body}", links.concat()))
}
