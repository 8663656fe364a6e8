//! SVG to PNG (resvg), for plots that must also open outside a browser. Text uses the system's
//! fonts; where there are none the labels are left out and the lines remain.

use anyhow::{Context, Result};
use resvg::{tiny_skia, usvg};

/// `svg` rasterised at twice its size, as PNG bytes.
pub fn from_svg(svg: &str) -> Result<Vec<u8>> {
    let mut opt = usvg::Options::default();
    let db = opt.fontdb_mut();
    db.load_system_fonts();
    // The SVG asks for `sans-serif`: name a family this system has.
    let families: Vec<String> = db.faces().flat_map(|f| f.families.iter().map(|(n, _)| n.clone())).collect();
    let known = ["DejaVu Sans", "Liberation Sans", "Noto Sans", "Arial", "Helvetica"];
    if let Some(f) = known.iter().map(|k| k.to_string()).find(|k| families.contains(k)).or_else(|| families.first().cloned()) {
        db.set_sans_serif_family(f);
    }
    let tree = usvg::Tree::from_str(svg, &opt).context("parsing the SVG")?;
    let scale = 2.0;
    let size = tree.size().to_int_size().scale_by(scale).context("an empty SVG")?;
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height()).context("allocating the image")?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(&tree, tiny_skia::Transform::from_scale(scale, scale), &mut pixmap.as_mut());
    pixmap.encode_png().context("encoding the PNG")
}

#[cfg(test)]
mod tests {
    /// A chart's PNG is an image of its size ×2 with the line drawn on white.
    #[test]
    fn a_chart_becomes_a_png() {
        let svg = r##"<svg xmlns="http://www.w3.org/2000/svg" width="40" height="20"><polyline points="0,10 40,10" stroke="#f00" stroke-width="4" fill="none"/></svg>"##;
        let png = super::from_svg(svg).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (80, 40));
        assert_eq!(img.get_pixel(40, 20).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(40, 2).0, [255, 255, 255]);
    }
}
