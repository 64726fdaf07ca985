#[path = "common/splat.rs"]
mod splat_common;
use gaussiangraph::splat::raster::{RenderOptions, Renderer};
use gaussiangraph::splat::scene::GpuScene;
use gaussiangraph::splat::{Camera, RenderSettings, densify, loss};
use rand::SeedableRng;
use std::time::Instant;

#[test]
fn profile_fox() {
    let ctx = splat_common::gpu().unwrap();
    let ds = gaussiangraph::scene::load_dataset(&splat_common::data_dir().join("fox"), &Default::default()).unwrap();
    let xyz: Vec<[f32; 3]> = ds.points.iter().map(|p| p.xyz.map(|v| v as f32)).collect();
    let rgb: Vec<[f32; 3]> = ds.points.iter().map(|p| p.rgb.map(|v| v as f32 / 255.0)).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let rows = densify::rows_from_points(&xyz, &rgb, 0, &mut rng);
    let scene = GpuScene::new(&ctx, &rows, 0, None).unwrap();
    let mut r = Renderer::new(&ctx, 0).unwrap();
    let cam = Camera::from_view(&ds.views[3], 4);
    let opts = RenderOptions { settings: RenderSettings { sh_degree: 0, ..Default::default() }, ..Default::default() };
    let hw = (cam.width * cam.height) as usize;
    let target = vec![0.5f32; 3 * hw];
    for _ in 0..3 {
        let t = Instant::now();
        let st = r.forward(&ctx, &scene, &cam, &opts).unwrap();
        ctx.wait().unwrap();
        let t1 = t.elapsed();
        let img = ctx.read::<f32>(r.image_buffer().unwrap(), 0, 3 * hw).unwrap();
        let t2 = t.elapsed();
        let lo = loss::loss_and_grad(&img, &target, cam.width as usize, cam.height as usize, 0.2);
        let t3 = t.elapsed();
        r.backward(&ctx, &scene, &lo.grad, true).unwrap();
        ctx.wait().unwrap();
        let t4 = t.elapsed();
        eprintln!("{}x{} visible {} isect {}: fwd {:?} read {:?} loss {:?} bwd {:?}", cam.width, cam.height, st.visible, st.intersections, t1, t2 - t1, t3 - t2, t4 - t3);
    }
}
