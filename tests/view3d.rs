//! The 3-D view of report.html in a real browser (headless Chromium): it loads offline with no
//! console message, draws what it was given, and the screenshot shows the surface, the path
//! and the calyces.

mod common;

use std::path::Path;

use raul::geometry::isosurface::{labelmap_surface, SurfaceOptions};
use raul::geometry::labelmap::Labelmap;
use raul::view3d::{ViewCalyx, ViewQuery};

/// Pixels of the screenshot near `rgb` (each channel within `tol`).
pub fn pixels_near(png: &Path, rgb: [u8; 3], tol: i32) -> usize {
    let img = image::open(png).unwrap().to_rgb8();
    img.pixels()
        .filter(|p| (0..3).all(|k| (p[k] as i32 - rgb[k] as i32).abs() <= tol))
        .count()
}

#[test]
fn the_3d_view_loads_in_headless_chromium_and_shows_the_kidney_and_the_path() {
    let dir = common::scratch("view3d");
    let map = Labelmap::read(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/labelmaps/t-junction.seg.nrrd"),
    )
    .unwrap();
    let (layer, value) = map.select(None, Some("collecting system")).unwrap();
    let (mesh, _) =
        labelmap_surface(&map, layer, value, false, &SurfaceOptions::default()).unwrap();
    // Up the trunk (RAS: x = 5, y = -10), a gap, then out along the branch.
    let mut t_s = Vec::new();
    let mut position_mm = Vec::new();
    for i in 0..120 {
        let t = i as f64 * 0.1;
        t_s.push(t);
        position_mm.push(match i {
            0..=49 => Some([5.0, -10.0, -18.0 + 0.46 * i as f64]),
            50..=59 => None,
            _ => Some([5.0 - 0.3 * (i - 60) as f64, -10.0, 5.0]),
        });
    }
    let query = ViewQuery {
        id: "p01".into(),
        group: "expert".into(),
        t_s,
        position_mm,
        calyces: vec![
            ViewCalyx {
                name: "branch".into(),
                tip_mm: [-17.0, -10.0, 5.0],
                status: "visited".into(),
            },
            ViewCalyx {
                name: "top".into(),
                tip_mm: [5.0, -10.0, 25.0],
                status: "missed".into(),
            },
        ],
    };
    let html = format!(
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><style>{}</style></head><body>{}{}</body></html>",
        raul::view3d::STYLE,
        raul::view3d::fragment("view-test", &mesh, "RAS", &[query]),
        raul::view3d::script()
    );
    let page = dir.join("report.html");
    std::fs::write(&page, html).unwrap();
    let run = common::chromium(&page, &dir.join("report.png"), 700);
    assert!(run.console.is_empty(), "console: {:?}", run.console);
    assert_eq!(
        common::view_attribute(&run.dom, "view-test", "data-error"),
        None
    );
    let drawn = common::view_attribute(&run.dom, "view-test", "data-drawn")
        .unwrap_or_else(|| panic!("the view did not draw: {}", run.dom));
    println!("drawn: {drawn}; screenshot {}", run.screenshot.display());
    assert!(
        drawn.ends_with(", 110 points, 1 gaps, 2 calyces"),
        "{drawn}"
    );
    let triangles: usize = drawn.split(' ').next().unwrap().parse().unwrap();
    assert!(
        (1000..=raul::view3d::MAX_TRIANGLES).contains(&triangles),
        "{drawn}"
    );
    // What a person sees: the calyx markers (reached green, missed red) and the path's
    // colours at both ends of the time scale, beside the surface.
    let shot = &run.screenshot;
    let green = pixels_near(shot, [0x1a, 0x98, 0x50], 12);
    let red = pixels_near(shot, [0xd7, 0x30, 0x27], 12);
    let early = pixels_near(shot, [68, 1, 84], 25);
    let late = pixels_near(shot, [253, 231, 37], 25);
    println!("pixels: green {green}, red {red}, early {early}, late {late}");
    assert!(green > 40 && red > 40, "markers: green {green}, red {red}");
    assert!(
        early > 20 && late > 20,
        "path colours: early {early}, late {late}"
    );
}
