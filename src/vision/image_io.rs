//! 8-bit images in memory and their PNG input/output.
//!
//! [`Image8`] is an interleaved row-major `u8` image: `data[(y·width + x)·channels + c]`, with
//! 1 (L), 3 (RGB) or 4 (RGBA) channels. Conversions follow Pillow's (`Image.convert`), since the
//! upstream pipelines read their inputs with Pillow:
//! - RGB/RGBA → L: `L = (19595·R + 38470·G + 7471·B + 2¹⁵) >> 16` (ITU-R 601-2 luma, alpha ignored);
//! - RGBA → RGB drops alpha; L → RGB copies the value; RGB → RGBA adds alpha 255.

use crate::{Error, Result};
use std::path::Path;

/// An interleaved 8-bit image, `data.len() == width·height·channels`, channels ∈ {1, 3, 4}.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image8 {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<u8>,
}

impl Image8 {
    /// A `width × height × channels` image filled with `value`.
    pub fn filled(width: usize, height: usize, channels: usize, value: u8) -> Self {
        Image8 {
            width,
            height,
            channels,
            data: vec![value; width * height * channels],
        }
    }

    /// Wrap `data`; checks the length and the channel count.
    pub fn from_vec(width: usize, height: usize, channels: usize, data: Vec<u8>) -> Result<Self> {
        if !matches!(channels, 1 | 3 | 4) {
            return Err(Error::invalid(format!(
                "image: {channels} channels (expected 1, 3 or 4)"
            )));
        }
        if data.len() != width * height * channels {
            return Err(Error::shape(
                "image",
                format!(
                    "{} bytes for {width}×{height}×{channels} (= {})",
                    data.len(),
                    width * height * channels
                ),
            ));
        }
        Ok(Image8 {
            width,
            height,
            channels,
            data,
        })
    }

    /// The value of channel `c` at `(x, y)` (no bounds check beyond the slice's).
    #[inline]
    pub fn get(&self, x: usize, y: usize, c: usize) -> u8 {
        self.data[(y * self.width + x) * self.channels + c]
    }

    /// Pillow's `convert('L')`.
    pub fn to_l(&self) -> Image8 {
        let data = match self.channels {
            1 => self.data.clone(),
            _ => self
                .data
                .chunks_exact(self.channels)
                .map(|p| luma601(p[0], p[1], p[2]))
                .collect(),
        };
        Image8 {
            width: self.width,
            height: self.height,
            channels: 1,
            data,
        }
    }

    /// Pillow's `convert('RGB')` (alpha dropped, gray replicated).
    pub fn to_rgb(&self) -> Image8 {
        let data = match self.channels {
            3 => self.data.clone(),
            1 => self.data.iter().flat_map(|&v| [v, v, v]).collect(),
            _ => self
                .data
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect(),
        };
        Image8 {
            width: self.width,
            height: self.height,
            channels: 3,
            data,
        }
    }

    /// Pillow's `convert('RGBA')` (alpha 255 added where there is none).
    pub fn to_rgba(&self) -> Image8 {
        let data = match self.channels {
            4 => self.data.clone(),
            1 => self.data.iter().flat_map(|&v| [v, v, v, 255]).collect(),
            _ => self
                .data
                .chunks_exact(3)
                .flat_map(|p| [p[0], p[1], p[2], 255])
                .collect(),
        };
        Image8 {
            width: self.width,
            height: self.height,
            channels: 4,
            data,
        }
    }

    /// One channel as an L image.
    pub fn channel(&self, c: usize) -> Image8 {
        let data = self
            .data
            .chunks_exact(self.channels)
            .map(|p| p[c.min(self.channels - 1)])
            .collect();
        Image8 {
            width: self.width,
            height: self.height,
            channels: 1,
            data,
        }
    }
}

/// Pillow's `L24`: `(19595·R + 38470·G + 7471·B + 0x8000) >> 16`.
#[inline]
pub fn luma601(r: u8, g: u8, b: u8) -> u8 {
    ((r as u32 * 19595 + g as u32 * 38470 + b as u32 * 7471 + 0x8000) >> 16) as u8
}

/// Decode an image file (PNG or JPEG) as it is stored: L (also L+alpha → L, alpha dropped), RGB or RGBA;
/// 16-bit images are reduced to 8 bits. The error names the file and says it is not a readable
/// image. PNG decoding is lossless, so it equals Pillow's; JPEG decoding (zune-jpeg) may differ
/// from Pillow's libjpeg by a level here and there.
pub fn load_image(path: &Path) -> Result<Image8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::format(
            path,
            "not an image file (unknown format; PNG or JPEG expected)",
        ));
    }
    let img = reader
        .decode()
        .map_err(|e| Error::format(path, format!("cannot decode image: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::format(path, "image has no pixels"));
    }
    use image::ColorType as C;
    let (channels, data) = match img.color() {
        C::L8 | C::L16 | C::La8 | C::La16 => (1, img.to_luma8().into_raw()),
        C::Rgb8 | C::Rgb16 | C::Rgb32F => (3, img.to_rgb8().into_raw()),
        _ => (4, img.to_rgba8().into_raw()),
    };
    Image8::from_vec(w, h, channels, data).map_err(|e| Error::format(path, e.to_string()))
}

/// [`load_image`] then Pillow's `convert('RGB')` (alpha dropped; [`load_image`] keeps it).
pub fn load_rgb(path: &Path) -> Result<Image8> {
    Ok(load_image(path)?.to_rgb())
}

/// [`load_image`] then Pillow's `convert('RGBA')`.
pub fn load_rgba(path: &Path) -> Result<Image8> {
    Ok(load_image(path)?.to_rgba())
}

/// [`load_image`] then Pillow's `convert('L')` (how the pipelines read masks).
pub fn load_l(path: &Path) -> Result<Image8> {
    Ok(load_image(path)?.to_l())
}

/// Write `img` as an 8-bit PNG (L, RGB or RGBA by its channel count).
pub fn save_png(img: &Image8, path: &Path) -> Result<()> {
    let ct = match img.channels {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        4 => image::ExtendedColorType::Rgba8,
        c => return Err(Error::invalid(format!("save_png: {c} channels"))),
    };
    image::save_buffer_with_format(
        path,
        &img.data,
        img.width as u32,
        img.height as u32,
        ct,
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::format(path, format!("cannot write PNG: {e}")))
}
