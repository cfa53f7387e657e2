use contactgen::flow::rng::Rng;
use contactgen::models::random::{vae_json, write_random_checkpoint};
fn main() {
    let d = std::path::Path::new("/tmp/dbgdec");
    write_random_checkpoint(&d.join("ss_dec"), &vae_json(true, &[512, 128, 32]), 4).unwrap();
    let r: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let z = Rng::new(3).normals(8 * r * r * r);
    contactgen::weights::safetensors::write_f32(&d.join(format!("z{r}.safetensors")), &[("z", &[1, 8, r, r, r], &z)]).unwrap();
}
