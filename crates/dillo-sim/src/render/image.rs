//! RGB frames and their PNG / JPEG encodings.
use std::path::Path;

use super::RenderError;

/// An RGB image, rows top to bottom, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Frame {
    /// From OpenGL's bottom-up rows.
    pub(crate) fn from_bottom_up(width: u32, height: u32, mut rgb: Vec<u8>) -> Self {
        let row = width as usize * 3;
        let h = height as usize;
        for y in 0..h / 2 {
            let (top, bottom) = rgb.split_at_mut((h - 1 - y) * row);
            top[y * row..(y + 1) * row].swap_with_slice(&mut bottom[..row]);
        }
        Frame { width, height, rgb }
    }

    /// The pixel at (x, y), y from the top.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// PNG bytes.
    pub fn to_png(&self) -> Result<Vec<u8>, RenderError> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc
                .write_header()
                .map_err(|e| RenderError::Failed(format!("PNG: {e}")))?;
            w.write_image_data(&self.rgb)
                .map_err(|e| RenderError::Failed(format!("PNG: {e}")))?;
        }
        Ok(out)
    }

    /// JPEG bytes at `quality` (1-100).
    pub fn to_jpeg(&self, quality: u8) -> Result<Vec<u8>, RenderError> {
        let mut out = Vec::new();
        let enc = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
        enc.encode(
            &self.rgb,
            self.width as u16,
            self.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(|e| RenderError::Failed(format!("JPEG: {e}")))?;
        Ok(out)
    }

    /// Write a PNG atomically (temporary file, then rename).
    pub fn save_png(&self, path: &Path) -> Result<(), RenderError> {
        let bytes = self.to_png()?;
        write_atomic(path, &bytes)
    }
}

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RenderError> {
    crate::atomic::write_file(path, bytes).map_err(|e| RenderError::Io {
        path: e.path,
        source: e.source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_flipped_and_encodings_decode() {
        // 2x3 image, bottom-up rows 0,1,2 -> top-down 2,1,0.
        let rgb: Vec<u8> = (0..3u8).flat_map(|r| [r; 6]).collect();
        let f = Frame::from_bottom_up(2, 3, rgb);
        assert_eq!(f.pixel(0, 0), [2; 3]);
        assert_eq!(f.pixel(1, 1), [1; 3]);
        assert_eq!(f.pixel(0, 2), [0; 3]);
        let png = f.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let dec = png::Decoder::new(std::io::Cursor::new(png));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size()];
        r.next_frame(&mut buf).unwrap();
        assert_eq!(&buf[..f.rgb.len()], &f.rgb[..]);
        let jpg = f.to_jpeg(90).unwrap();
        assert_eq!(&jpg[..2], &[0xFF, 0xD8]);
    }
}
