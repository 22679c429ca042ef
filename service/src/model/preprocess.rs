//! View preprocessing (reference §1.1, §9): u8 RGB (H, W, 3) of any size → resize to 224×224
//! (`image::resize_u8`; a 224 view is untouched) → optional TF centre crop of 0.9 area (`center_crop_tf`)
//! → per-backbone normalisation into CHW f32 (DINOv2 constants, SigLIP constants).

use cleangate_kernels::copy::cast;
use cleangate_kernels::image::{center_crop_tf, normalize_u8, resize_u8};
use cleangate_kernels::{DType, Device, Tensor};

use super::config::ImageNorm;
use super::error::InferError;
use super::ViewRef;

/// Area of the centre crop box (side √0.9).
pub const CENTER_CROP_AREA: f32 = 0.9;

/// One view after preprocessing.
pub struct PreparedView {
    pub image: Tensor,         // u8 (224, 224, 3) after resize and the optional crop, on the host
    pub pixels_dino: Tensor,   // (3, 224, 224): f32 on the CPU, the activation dtype on CUDA
    pub pixels_siglip: Tensor, // (3, 224, 224)
}

/// Checks one view's header against its bytes.
pub fn check_view(index: usize, v: &ViewRef<'_>) -> Result<(), InferError> {
    if v.height == 0 || v.width == 0 {
        return Err(InferError::View { index, message: format!("empty view {}x{}", v.height, v.width) });
    }
    let want = v.height.checked_mul(v.width).and_then(|n| n.checked_mul(3));
    if want != Some(v.data.len()) {
        return Err(InferError::View {
            index,
            message: format!(
                "data has {} bytes, a {}x{} RGB view needs {}",
                v.data.len(),
                v.height,
                v.width,
                v.height * v.width * 3
            ),
        });
    }
    Ok(())
}

/// Preprocesses one (already checked) view to `size`×`size` on the CPU (f32 pixels).
pub fn prepare_view(
    index: usize,
    v: &ViewRef<'_>,
    size: usize,
    center_crop: bool,
    norm: &ImageNorm,
) -> Result<PreparedView, InferError> {
    prepare_view_on(index, v, size, center_crop, norm, &Device::Cpu, DType::F32)
}

/// The host part of preprocessing: check, resize to `size`, optional TF centre crop → u8 (size, size, 3).
pub fn prepare_image(index: usize, v: &ViewRef<'_>, size: usize, center_crop: bool) -> Result<Tensor, InferError> {
    check_view(index, v)?;
    let view_err = |e: cleangate_kernels::KernelError| InferError::View { index, message: e.to_string() };
    let img = Tensor::from_u8(&[v.height, v.width, 3], v.data.to_vec())?;
    let img = if v.height == size && v.width == size { img } else { resize_u8(&img, size, size).map_err(view_err)? };
    if center_crop {
        center_crop_view(index, &img)
    } else {
        Ok(img)
    }
}

/// The resize step of `prepare_image` on `device`: the (checked) view uploaded as it came and resized there to
/// `size`×`size` (`image::resize_u8`, the same bits on every device); u8 (size, size, 3) on `device`.
pub fn resize_on(index: usize, v: &ViewRef<'_>, size: usize, device: &Device) -> Result<Tensor, InferError> {
    check_view(index, v)?;
    let img = Tensor::from_u8(&[v.height, v.width, 3], v.data.to_vec())?.to_device(device)?;
    resize_u8(&img, size, size).map_err(|e| InferError::View { index, message: e.to_string() })
}

/// The TF centre crop step of `prepare_image` on a view already at the model's size (u8 (S, S, 3) on the host):
/// for a view the embedding stage resized already (`Embeddings::host_resized`), so that the pixel term does not
/// resize it a second time.
pub fn center_crop_view(index: usize, img: &Tensor) -> Result<Tensor, InferError> {
    center_crop_tf(img, CENTER_CROP_AREA).map_err(|e| InferError::View { index, message: e.to_string() })
}

/// Preprocesses one view: resize and crop of the u8 image on the host (the u8 view is the one upload),
/// then normalisation on `device` into pixels of dtype `act` (f32 on the CPU).
pub fn prepare_view_on(
    index: usize,
    v: &ViewRef<'_>,
    size: usize,
    center_crop: bool,
    norm: &ImageNorm,
    device: &Device,
    act: DType,
) -> Result<PreparedView, InferError> {
    let img = prepare_image(index, v, size, center_crop)?;
    if device.is_cpu() {
        let pixels_dino = normalize_u8(&img, norm.mean[0], norm.std[0])?;
        let pixels_siglip = normalize_u8(&img, norm.mean[1], norm.std[1])?;
        return Ok(PreparedView { image: img, pixels_dino, pixels_siglip });
    }
    let on_dev = img.to_device(device)?;
    let to_act = |t: Tensor| -> Result<Tensor, InferError> {
        if t.dtype() == act {
            Ok(t)
        } else {
            Ok(cast(&t, act)?)
        }
    };
    let pixels_dino = to_act(normalize_u8(&on_dev, norm.mean[0], norm.std[0])?)?;
    let pixels_siglip = to_act(normalize_u8(&on_dev, norm.mean[1], norm.std[1])?)?;
    Ok(PreparedView { image: img, pixels_dino, pixels_siglip })
}
