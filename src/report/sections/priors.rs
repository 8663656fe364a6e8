//! What the stages before training found: depth, flow and motion masks, and the scene analysis.

use std::fmt::Write as _;

use serde_json::Value;

use super::{pngs, spread};
use crate::report::html::{figure, json_view};
use crate::report::{Sources, THUMB};

pub(super) fn priors(src: &Sources) -> Option<String> {
    let depth = src.artifact("depth").map(|d| d.join("preview"));
    let flow = src.artifact("flow").map(|d| d.join("flow_preview"));
    let masks = src.artifact("masks").map(|d| d.join("preview"));
    let frames = src.artifact("frames").map(|d| d.join("frames"));
    let base = depth.iter().chain(masks.iter()).chain(frames.iter()).map(|d| pngs(d)).find(|v| !v.is_empty())?;
    let mut body = String::from("<p>The priors training uses: monocular depth (disparity), forward optical flow (colour wheel), and the motion masks (moving pixels).</p>");
    for name in spread(&base, 3) {
        let stem = name.trim_end_matches(".png");
        body.push_str(r#"<div class="row">"#);
        let cells = [
            (depth.as_ref().map(|d| d.join(&name)), format!("depth {stem}")),
            // The last frame has no next one: its backward flow instead.
            (flow.as_ref().map(|d| d.join(format!("{stem}_fwd.png"))).filter(|p| p.exists()), format!("flow {stem} → next")),
            (flow.as_ref().map(|d| d.join(format!("{stem}_bwd.png"))).filter(|_| flow.as_ref().is_some_and(|d| !d.join(format!("{stem}_fwd.png")).exists())), format!("flow {stem} → previous")),
            (masks.as_ref().map(|d| d.join(&name)), format!("motion mask {stem}")),
        ];
        for (p, c) in cells {
            if let Some(f) = p.and_then(|p| figure(&p, &c, THUMB)) {
                body.push_str(&f);
            }
        }
        body.push_str("</div>");
    }
    for (stage, title) in [("depth", "depth"), ("flow", "flow"), ("masks", "masks")] {
        if let Some(s) = src.json(stage, "summary.json").filter(Value::is_object) {
            let scalars: serde_json::Map<String, Value> = s.as_object().expect("object").iter().filter(|(_, v)| !v.is_object() && !v.is_array()).map(|(k, v)| (k.clone(), v.clone())).collect();
            if !scalars.is_empty() {
                let _ = write!(body, "<details><summary>{title} summary</summary>{}</details>", json_view(&Value::Object(scalars), 1));
            }
        }
    }
    Some(body)
}

pub(super) fn analysis(src: &Sources) -> Option<String> {
    let d = src.json("analyze", "decisions.json")?;
    Some(format!("<p>What the analyze stage measured, what it decided for this clip, and why (<code>decisions.json</code>).</p>{}", json_view(&d, 0)))
}
