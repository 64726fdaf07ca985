#[path = "common/splat.rs"]
mod splat_common;
use gaussiangraph::splat::raster::{RenderOptions, Renderer};
use gaussiangraph::splat::scene::GpuScene;
use gaussiangraph::splat::{RenderSettings, layout};
use std::time::Instant;

#[test]
fn profile() {
    let ctx = splat_common::gpu().unwrap();
    let gt = splat_common::ground_truth(400, 1);
    let rows = layout::rows_from_cloud(&gt);
    let scene = GpuScene::new(&ctx, &rows, 0, None).unwrap();
    let mut r = Renderer::new(&ctx, 0).unwrap();
    let size: u32 = std::env::var("SZ")
        .map(|v| v.parse().unwrap())
        .unwrap_or(64);
    let cam = splat_common::orbit_camera(3, 24, 3.0, size);
    let opts = RenderOptions {
        settings: RenderSettings {
            sh_degree: 0,
            ..Default::default()
        },
        ..Default::default()
    };
    let dl = vec![0.001f32; 3 * (size * size) as usize];
    for _ in 0..3 {
        let t = Instant::now();
        r.forward(&ctx, &scene, &cam, &opts).unwrap();
        ctx.wait().unwrap();
        let t1 = t.elapsed();
        let _img = ctx
            .read::<f32>(r.image_buffer().unwrap(), 0, 3 * (size * size) as usize)
            .unwrap();
        let t2 = t.elapsed();
        r.backward(&ctx, &scene, &dl, true).unwrap();
        ctx.wait().unwrap();
        let t3 = t.elapsed();
        let t4 = Instant::now();
        r.forward(&ctx, &scene, &cam, &opts).unwrap();
        ctx.wait().unwrap();
        eprintln!("fwd again {:?}", t4.elapsed());
        eprintln!("fwd {:?} read {:?} bwd {:?}", t1, t2 - t1, t3 - t2);
    }
}
