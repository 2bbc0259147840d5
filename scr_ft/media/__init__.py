"""Decoding media: JPEG images and frame-exact video reads (OpenCV)."""

from .image import decode_image, encode_jpeg, read_image_file, resize_center_crop
from .video import VideoReader

__all__ = ["VideoReader", "decode_image", "encode_jpeg", "read_image_file", "resize_center_crop"]
