//! The surface RAUL makes from a phantom's segmentation against the phantom's own mesh (both
//! written by `raul synth` from the same SDF): volume, distance between the surfaces, and the
//! centerline length from each (README, "The CT: a mesh or a segmentation").
//!
//!     cargo run --release --example segmentation_surface -- PHANTOM_DIR...
//!
//! A PHANTOM_DIR holds `ct/segmentation.seg.nrrd` and `ct/surface.stl` (e.g. a `raul synth
//! --trajectories-only` folder, or one of its `phantom-NN/`).

use std::path::Path;
use std::time::Instant;

use raul::anatomy::centerline::{extract_centerline, CenterlineOptions};
use raul::geometry::isosurface::{enclosed_volume, labelmap_surface, SurfaceOptions};
use raul::geometry::labelmap::Labelmap;
use raul::geometry::mesh::{MeshSurface, TriMesh};

fn main() {
    println!(
        "| phantom | voxels | volume seg / mesh mm³ | seg→mesh mean / max mm | centerline seg / mesh mm | s |"
    );
    println!("|---|---|---|---|---|---|");
    for dir in std::env::args().skip(1) {
        let dir = Path::new(&dir);
        let t = Instant::now();
        let map = Labelmap::read(&dir.join("ct/segmentation.seg.nrrd")).unwrap();
        let (layer, value) = map.select(None, None).unwrap();
        let (ours, rep) =
            labelmap_surface(&map, layer, value, false, &SurfaceOptions::default()).unwrap();
        let seconds = t.elapsed().as_secs_f64();
        let mesh = TriMesh::read(&dir.join("ct/surface.stl")).unwrap();
        let surface = MeshSurface::new(mesh.clone());
        let d: Vec<f64> = ours
            .vertices()
            .iter()
            .map(|p| surface.distance(p))
            .collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let max = d.iter().cloned().fold(0.0, f64::max);
        let o = CenterlineOptions::default();
        let la = extract_centerline(&ours, None, &o).map_or(f64::NAN, |c| c.total_length_mm);
        let lb = extract_centerline(&mesh, None, &o).map_or(f64::NAN, |c| c.total_length_mm);
        println!(
            "| {} | {} | {:.1} / {:.1} ({:+.2}%) | {mean:.3} / {max:.3} | {la:.2} / {lb:.2} ({:+.2}%) | {seconds:.2} |",
            dir.display(),
            rep.voxels,
            rep.mesh_volume_mm3,
            enclosed_volume(mesh.vertices(), mesh.triangles()),
            100.0 * (rep.mesh_volume_mm3 / enclosed_volume(mesh.vertices(), mesh.triangles()) - 1.0),
            100.0 * (la / lb - 1.0),
        );
    }
}
