//! What a request carries: encoded bytes (JPEG, PNG, …) or a raw camera frame.

use crate::Error;
use crate::pb;

/// One image to ask about.
#[derive(Debug, Clone)]
pub enum Image {
    /// Encoded bytes (JPEG, PNG, WebP, BMP, TIFF, GIF); the server decodes them.
    Encoded(Vec<u8>),
    /// Pixels as a camera driver hands them over: no encode on the robot, no decode on the
    /// server.
    Raw(RawImage),
}

impl Image {
    /// Encoded bytes, as read from a file or a camera's JPEG output.
    pub fn encoded(bytes: impl Into<Vec<u8>>) -> Image {
        Image::Encoded(bytes.into())
    }

    /// The bytes of an encoded image file.
    pub fn open(path: impl AsRef<std::path::Path>) -> std::io::Result<Image> {
        std::fs::read(path).map(Image::Encoded)
    }

    pub(crate) fn into_request(self, request: &mut pb::PredictRequest) {
        match self {
            Image::Encoded(bytes) => request.image = bytes.into(),
            Image::Raw(raw) => request.raw = Some(raw.into_proto()),
        }
    }
}

impl From<RawImage> for Image {
    fn from(raw: RawImage) -> Image {
        Image::Raw(raw)
    }
}

impl From<image::RgbImage> for Image {
    fn from(img: image::RgbImage) -> Image {
        let (width, height) = img.dimensions();
        Image::Raw(RawImage::packed(
            width,
            height,
            PixelFormat::Rgb8,
            img.into_raw(),
        ))
    }
}

impl From<image::RgbaImage> for Image {
    fn from(img: image::RgbaImage) -> Image {
        let (width, height) = img.dimensions();
        Image::Raw(RawImage::packed(
            width,
            height,
            PixelFormat::Rgba8,
            img.into_raw(),
        ))
    }
}

impl From<image::GrayImage> for Image {
    fn from(img: image::GrayImage) -> Image {
        let (width, height) = img.dimensions();
        Image::Raw(RawImage::packed(
            width,
            height,
            PixelFormat::Mono8,
            img.into_raw(),
        ))
    }
}

/// The layout of a raw frame's pixels (the ROS `sensor_msgs/Image` encodings of that name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    /// OpenCV's order.
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
    /// Packed YUV 4:2:2, U Y V Y (ROS `yuv422`); BT.601 limited range, even width.
    Yuv422,
    /// Packed YUV 4:2:2, Y U Y V (ROS `yuv422_yuy2`).
    Yuv422Yuy2,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn channels(self) -> u32 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Mono8 => 1,
            PixelFormat::Yuv422 | PixelFormat::Yuv422Yuy2 => 2,
        }
    }

    fn proto(self) -> pb::PixelFormat {
        match self {
            PixelFormat::Rgb8 => pb::PixelFormat::Rgb8,
            PixelFormat::Bgr8 => pb::PixelFormat::Bgr8,
            PixelFormat::Rgba8 => pb::PixelFormat::Rgba8,
            PixelFormat::Bgra8 => pb::PixelFormat::Bgra8,
            PixelFormat::Mono8 => pb::PixelFormat::Mono8,
            PixelFormat::Yuv422 => pb::PixelFormat::Yuv422,
            PixelFormat::Yuv422Yuy2 => pb::PixelFormat::Yuv422Yuy2,
        }
    }
}

/// A raw frame: `height` rows of `row_stride` bytes, each starting with `width` pixels.
#[derive(Debug, Clone)]
pub struct RawImage {
    width: u32,
    height: u32,
    format: PixelFormat,
    row_stride: u32,
    data: Vec<u8>,
}

impl RawImage {
    /// A frame whose rows are `row_stride` bytes apart (a driver's padded buffer); `data`
    /// must hold exactly `row_stride × height` bytes. Fails when the sizes disagree.
    pub fn new(
        width: u32,
        height: u32,
        format: PixelFormat,
        row_stride: u32,
        data: impl Into<Vec<u8>>,
    ) -> Result<RawImage, Error> {
        let data = data.into();
        let row = u64::from(width) * u64::from(format.channels());
        if width == 0 || height == 0 {
            return Err(Error::InvalidRequest(format!(
                "a raw frame of {width}x{height} pixels"
            )));
        }
        if u64::from(row_stride) < row {
            return Err(Error::InvalidRequest(format!(
                "row_stride {row_stride} is shorter than a row of {width} {format:?} pixels ({row} bytes)"
            )));
        }
        let want = u64::from(row_stride) * u64::from(height);
        if data.len() as u64 != want {
            return Err(Error::InvalidRequest(format!(
                "a {width}x{height} {format:?} frame with row_stride {row_stride} holds {want} bytes, not {}",
                data.len()
            )));
        }
        Ok(RawImage {
            width,
            height,
            format,
            row_stride,
            data,
        })
    }

    /// A frame with packed rows (`width × channels` bytes each), from any byte slice.
    pub fn from_packed(
        width: u32,
        height: u32,
        format: PixelFormat,
        data: &[u8],
    ) -> Result<RawImage, Error> {
        RawImage::new(width, height, format, width * format.channels(), data)
    }

    /// Packed pixels whose size is known to match (from an `image` buffer).
    fn packed(width: u32, height: u32, format: PixelFormat, data: Vec<u8>) -> RawImage {
        RawImage {
            width,
            height,
            format,
            row_stride: width * format.channels(),
            data,
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn format(&self) -> PixelFormat {
        self.format
    }

    fn into_proto(self) -> pb::RawImage {
        pb::RawImage {
            width: self.width,
            height: self.height,
            pixel_format: self.format.proto() as i32,
            row_stride: self.row_stride,
            data: self.data.into(),
        }
    }
}
