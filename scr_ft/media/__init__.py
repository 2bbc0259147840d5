"""Decoding media: JPEG images (OpenCV) and frame-exact video reads (PyAV)."""

from .image import (
    check_header,
    decode_image,
    encode_jpeg,
    read_image_file,
    read_image_files,
    resize_center_crop,
)
from .video import VideoReader, square_bgr, to_bgr

__all__ = ["VideoReader", "check_header", "decode_image", "encode_jpeg", "read_image_file", "read_image_files", "resize_center_crop", "square_bgr", "to_bgr"]
