//! Writes resize cases for benches/gpu/resize_emu (the CUDA resize pass run on the host against the CPU op): per case
//! the sizes, both axes' tap tables (`image::resize_taps`), a seeded input and `image::resize_u8`'s output.
//!
//!   cargo run --release -p cleangate-kernels --example resize_cases -- OUT.txt

use std::io::Write;

use cleangate_kernels::image::{resize_taps, resize_u8};
use cleangate_kernels::Tensor;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args().nth(1).ok_or("usage: resize_cases OUT.txt")?;
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    // (h, w, out_h, out_w): LIBERO's 256, a VGA camera, the goldens' small shapes, one axis unchanged each way.
    let cases = [
        (256, 256, 224, 224),
        (480, 640, 224, 224),
        (17, 20, 5, 7),
        (8, 8, 13, 11),
        (10, 10, 10, 4),
        (7, 9, 12, 3),
        (3, 5, 1, 1),
        (224, 300, 224, 224),
        (300, 224, 224, 224),
    ];
    writeln!(f, "{}", cases.len())?;
    let mut seed = 12345u64;
    let join = |v: &mut dyn Iterator<Item = String>| v.collect::<Vec<_>>().join(" ");
    for (h, w, oh, ow) in cases {
        let px: Vec<u8> = (0..h * w * 3)
            .map(|_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (seed >> 56) as u8
            })
            .collect();
        let want = resize_u8(&Tensor::from_u8(&[h, w, 3], px.clone())?, oh, ow)?.to_vec_u8()?;
        writeln!(f, "{h} {w} {oh} {ow}")?;
        for (n_in, n_out) in [(w, ow), (h, oh)] {
            let t = resize_taps(n_in, n_out);
            writeln!(f, "{} {}", t.k.len(), join(&mut t.start.iter().map(|x| x.to_string())))?;
            writeln!(f, "{}", join(&mut t.at.iter().map(|x| x.to_string())))?;
            writeln!(f, "{}", join(&mut t.k.iter().map(|x| x.to_string())))?;
        }
        writeln!(f, "{}", join(&mut px.iter().map(|x| x.to_string())))?;
        writeln!(f, "{}", join(&mut want.iter().map(|x| x.to_string())))?;
    }
    Ok(())
}
