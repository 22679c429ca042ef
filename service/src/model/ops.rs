//! Small host-side tensor helpers the model files share (column split/concat, row ranges, position lists).
//! They copy; the heavy lifting stays in the kernel ops.

use cleangate_kernels::{KernelError, Tensor};

const OP: &str = "model::ops";

/// Splits x (t, Σw) into column blocks of widths `w`: [(t, w0), (t, w1), ...].
pub fn split_cols(x: &Tensor, widths: &[usize]) -> Result<Vec<Tensor>, KernelError> {
    let (t, c) = x.dims2(OP, "x")?;
    if widths.iter().sum::<usize>() != c {
        return Err(KernelError::Shape {
            op: OP,
            arg: "x",
            expected: format!("[_, {}]", widths.iter().sum::<usize>()),
            found: format!("{:?}", x.dims()),
        });
    }
    let xs = x.f32s(OP, "x")?;
    let mut out = Vec::with_capacity(widths.len());
    let mut start = 0;
    for &w in widths {
        let mut v = Vec::with_capacity(t * w);
        for r in 0..t {
            v.extend_from_slice(&xs[r * c + start..r * c + start + w]);
        }
        out.push(Tensor::from_f32(&[t, w], v)?);
        start += w;
    }
    Ok(out)
}

/// Concatenates (t, wi) blocks along columns → (t, Σwi).
pub fn concat_cols(parts: &[&Tensor]) -> Result<Tensor, KernelError> {
    let t = match parts.first() {
        Some(p) => p.dims2(OP, "parts")?.0,
        None => return Tensor::from_f32(&[0, 0], Vec::new()),
    };
    let mut widths = Vec::new();
    let mut slices = Vec::new();
    for p in parts {
        let (pt, w) = p.dims2(OP, "parts")?;
        if pt != t {
            return Err(KernelError::Shape {
                op: OP,
                arg: "parts",
                expected: format!("[{t}, _]"),
                found: format!("{:?}", p.dims()),
            });
        }
        widths.push(w);
        slices.push(p.f32s(OP, "parts")?);
    }
    let c: usize = widths.iter().sum();
    let mut v = Vec::with_capacity(t * c);
    for r in 0..t {
        for (s, &w) in slices.iter().zip(&widths) {
            v.extend_from_slice(&s[r * w..(r + 1) * w]);
        }
    }
    Tensor::from_f32(&[t, c], v)
}

/// Concatenates (ti, c) blocks along rows → (Σti, c).
pub fn concat_rows(parts: &[&Tensor]) -> Result<Tensor, KernelError> {
    let c = match parts.first() {
        Some(p) => p.dims2(OP, "parts")?.1,
        None => return Tensor::from_f32(&[0, 0], Vec::new()),
    };
    let mut v = Vec::new();
    let mut t = 0;
    for p in parts {
        let (pt, pc) = p.dims2(OP, "parts")?;
        if pc != c {
            return Err(KernelError::Shape {
                op: OP,
                arg: "parts",
                expected: format!("[_, {c}]"),
                found: format!("{:?}", p.dims()),
            });
        }
        v.extend_from_slice(p.f32s(OP, "parts")?);
        t += pt;
    }
    Tensor::from_f32(&[t, c], v)
}

/// Rows [a, b) of x (t, c) → (b − a, c).
pub fn rows(x: &Tensor, a: usize, b: usize) -> Result<Tensor, KernelError> {
    let (t, c) = x.dims2(OP, "x")?;
    if a > b || b > t {
        return Err(KernelError::Invalid { op: OP, what: format!("rows {a}..{b} of a {t}-row tensor") });
    }
    Tensor::from_f32(&[b - a, c], x.f32s(OP, "x")?[a * c..b * c].to_vec())
}

/// Positions 0..n as an (n) i32 tensor.
pub fn arange(n: usize) -> Result<Tensor, KernelError> {
    Tensor::from_i32(&[n], (0..n as i32).collect())
}
