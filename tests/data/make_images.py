"""Writes the image files the reader is tested on, with tools other than svdeblur.

One TIFF per layout (tifffile; rasterio, whose wheels ship GDAL; Pillow), a few PNGs (Pillow),
the pixel values each file holds as a `.npy` beside it (numpy), and `images/manifest.json`
describing what the reader must make of each: kept channels, depth, whether a dropped channel is
warned about, or the error it must give. Also `metadata/`: a georeferenced TIFF and a PNG with
every kind of metadata the restored frame must keep.

Run from the repository root:  python3 tests/data/make_images.py
(needs numpy, tifffile, imagecodecs, rasterio, pillow). The outputs are committed; the tests
read them and do not run this script.
"""

import json
import os

import numpy as np
import rasterio
import tifffile
from PIL import Image, ImageCms, PngImagePlugin
from PIL.TiffImagePlugin import ImageFileDirectory_v2
from rasterio.transform import from_origin

W, H = 64, 48
HERE = os.path.dirname(os.path.abspath(__file__))
IMAGES = os.path.join(HERE, "images")
META = os.path.join(HERE, "metadata")


def pattern(channels, dtype):
    """A pattern that differs per pixel and channel, full range of the type (floats in [0, 1])."""
    y, x = np.mgrid[0:H, 0:W]
    planes = []
    for c in range(channels):
        v = (x * 37 + y * 91 + c * 1013 + (x * y) % 17) % 251 / 250.0
        planes.append(v)
    a = np.stack(planes, axis=-1) if channels > 1 else planes[0]
    if dtype == np.uint8:
        return np.round(a * 255).astype(np.uint8)
    if dtype == np.uint16:
        return np.round(a * 65535).astype(np.uint16)
    return a.astype(dtype)


manifest = {"files": [], "errors": []}


def entry(name, data, keep, depth, dropped=None, writer=""):
    np.save(os.path.join(IMAGES, name + ".npy"), data)
    manifest["files"].append(
        {
            "file": name,
            "pixels": name + ".npy",
            "keep": keep,
            "depth": depth,
            "dropped": dropped,
            "writer": writer,
        }
    )


def tiff(name, data, keep, depth, dropped=None, **kw):
    """`data` is (height, width[, channels]); a planar file is given its bands first."""
    stored = np.moveaxis(data, -1, 0) if kw.get("planarconfig") == "separate" else data
    tifffile.imwrite(os.path.join(IMAGES, name), stored, **kw)
    entry(name, data, keep, depth, dropped, "tifffile " + tifffile.__version__)


def main():
    os.makedirs(IMAGES, exist_ok=True)
    os.makedirs(META, exist_ok=True)
    u8, u16, f32 = np.uint8, np.uint16, np.float32

    # tifffile: strips, tiles, compressions, byte orders, sample types, alpha, BigTIFF.
    tiff("gray_u8.tif", pattern(1, u8), 1, "u8", photometric="minisblack")
    tiff("gray_u16_lzw_bigendian.tif", pattern(1, u16), 1, "u16",
         photometric="minisblack", compression="lzw", byteorder=">")
    tiff("gray_f32_deflate_tiled.tif", pattern(1, f32), 1, "f32",
         photometric="minisblack", compression="zlib", tile=(16, 16))
    tiff("gray_f64_bigendian.tif", pattern(1, np.float64), 1, "f32",
         photometric="minisblack", byteorder=">")
    tiff("gray_u8_packbits_rows4.tif", pattern(1, u8), 1, "u8",
         photometric="minisblack", compression="packbits", rowsperstrip=4)
    tiff("gray_u16_deflate_predictor.tif", pattern(1, u16), 1, "u16",
         photometric="minisblack", compression="zlib", predictor=True)
    tiff("gray_alpha_u16.tif", pattern(2, u16), 1, "u16", "alpha",
         photometric="minisblack", extrasamples=["unassalpha"], planarconfig="contig")
    tiff("rgb_u8_chunky.tif", pattern(3, u8), 3, "u8", photometric="rgb", planarconfig="contig")
    tiff("rgb_u8_planar_packbits.tif", pattern(3, u8), 3, "u8",
         photometric="rgb", planarconfig="separate", compression="packbits")
    tiff("rgb_u16_tiled_lzw_bigendian.tif", pattern(3, u16), 3, "u16",
         photometric="rgb", compression="lzw", tile=(16, 32), byteorder=">")
    tiff("rgb_f32_planar_tiled_deflate.tif", pattern(3, f32), 3, "f32",
         photometric="rgb", planarconfig="separate", tile=(16, 16), compression="zlib")
    tiff("rgba_u8.tif", pattern(4, u8), 3, "u8", "alpha",
         photometric="rgb", extrasamples=["unassalpha"])
    tiff("rgba_u16_planar_lzw.tif", pattern(4, u16), 3, "u16", "alpha",
         photometric="rgb", planarconfig="separate", compression="lzw",
         extrasamples=["assocalpha"])
    tiff("rgb_f32_bigtiff.tif", pattern(3, f32), 3, "f32", photometric="rgb", bigtiff=True)
    tiff("gray_u16_bigtiff_tiled_bigendian.tif", pattern(1, u16), 1, "u16",
         photometric="minisblack", bigtiff=True, tile=(16, 16), byteorder=">")

    # rasterio (GDAL): band-interleaved RGB, pixel-interleaved gray with LZW, tiled float.
    def gdal(name, data, keep, depth, **kw):
        bands = data[np.newaxis] if data.ndim == 2 else np.moveaxis(data, -1, 0)
        with rasterio.open(
            os.path.join(IMAGES, name), "w", driver="GTiff", width=W, height=H,
            count=bands.shape[0], dtype=bands.dtype, crs="EPSG:32633",
            transform=from_origin(500000.0, 5200000.0, 0.5, 0.5), **kw,
        ) as dst:
            dst.write(bands)
        entry(name, data, keep, depth, None, "rasterio " + rasterio.__version__
              + " (GDAL " + rasterio.__gdal_version__ + ")")

    gdal("gdal_rgb_u8_band_interleaved.tif", pattern(3, u8), 3, "u8",
         interleave="band", photometric="RGB")
    gdal("gdal_gray_u16_lzw.tif", pattern(1, u16), 1, "u16", compress="lzw")
    gdal("gdal_rgb_u16_tiled_deflate_predictor.tif", pattern(3, u16), 3, "u16",
         tiled=True, blockxsize=16, blockysize=16, compress="deflate", predictor=2,
         interleave="pixel")
    gdal("gdal_gray_f32_tiled_deflate.tif", pattern(1, f32), 1, "f32",
         tiled=True, blockxsize=32, blockysize=16, compress="deflate")

    # Pillow: PNGs of each colour type and depth.
    def png(name, data, mode, keep, depth, dropped=None):
        Image.fromarray(data).convert(mode).save(os.path.join(IMAGES, name))
        entry(name, data, keep, depth, dropped, "Pillow " + Image.__version__)

    png("gray_u8.png", pattern(1, u8), "L", 1, "u8")
    png("gray_u16.png", pattern(1, u16), "I;16", 1, "u16")  # Pillow's 16-bit gray
    png("rgb_u8.png", pattern(3, u8), "RGB", 3, "u8")
    png("rgba_u8.png", pattern(4, u8), "RGBA", 3, "u8", "alpha")
    png("gray_alpha_u8.png", pattern(2, u8), "LA", 1, "u8", "alpha")

    # What must be refused, naming what is unsupported.
    def bad(name, data, words, **kw):
        tifffile.imwrite(os.path.join(IMAGES, name), data, **kw)
        manifest["errors"].append({"file": name, "words": words})

    bad("cmyk_u8.tif", pattern(4, u8), ["4 samples per pixel", "PhotometricInterpretation CMYK"],
        photometric="separated")
    bad("gray_i16.tif", pattern(1, u16).astype(np.int16), ["16-bit signed integer"],
        photometric="minisblack")
    bad("gray_u32.tif", pattern(1, u16).astype(np.uint32), ["32-bit unsigned integer"],
        photometric="minisblack")

    with open(os.path.join(IMAGES, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")

    make_metadata()


def make_metadata():
    """A georeferenced RGB TIFF with GeoTIFF, GDAL, descriptive, EXIF, GPS, XMP and ICC
    metadata (GDAL writes the georeferencing, Pillow the file), and a PNG with ICC, EXIF and
    text chunks (Pillow)."""
    data = pattern(3, np.uint8)
    geo = os.path.join(META, "gdal_source.tif")
    with rasterio.open(
        geo, "w", driver="GTiff", width=W, height=H, count=3, dtype="uint8",
        crs="EPSG:32633", transform=from_origin(500000.0, 5200000.0, 0.5, 0.5), nodata=0,
    ) as dst:
        dst.write(np.moveaxis(data, -1, 0))
        dst.update_tags(ACQUISITION="2024-05-01T10:00:00Z", PLATFORM="survey aircraft D-EFGH")
    tags = tifffile.TiffFile(geo).pages[0].tags
    os.remove(geo)
    # The same georeferencing in a big-endian, LZW-compressed 16-bit TIFF written by tifffile.
    codes = {2: "s", 3: "H", 12: "d"}
    extratags = [
        (code, codes[int(tags[code].dtype)], tags[code].count, tags[code].value, True)
        for code in (33550, 33922, 34735, 34737, 42112, 42113)
    ] + [(271, "s", 0, "Acme Aerial", True), (272, "s", 0, "AeroCam 9", True)]
    tifffile.imwrite(
        os.path.join(META, "bigendian.tif"), pattern(1, np.uint16), byteorder=">",
        photometric="minisblack", compression="lzw", description="big-endian frame 5",
        datetime="2024:05:01 10:00:05", extratags=extratags, metadata=None,
    )
    ifd = ImageFileDirectory_v2()
    for code in (33550, 33922, 34735, 34737, 42112, 42113):
        t = tags[code]
        ifd[code] = t.value
        ifd.tagtype[code] = int(t.dtype)
    ifd[270] = "airborne frame 17, strip 3"
    ifd[306] = "2024:05:01 10:00:00"
    ifd[271] = "Acme Aerial"
    ifd[272] = "AeroCam 9"
    ifd[0x8769] = {0x9003: "2024:05:01 10:00:00", 0x829A: 1 / 500, 0x920A: 50.0}
    ifd[0x8825] = {1: "N", 2: (47.0, 6.0, 30.0), 3: "E", 4: (8.0, 30.0, 0.0)}
    xmp = (
        b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
        b'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description '
        b'xmlns:dc="http://purl.org/dc/elements/1.1/" dc:source="strip 3"/></rdf:RDF>'
        b"</x:xmpmeta>"
    )
    ifd[700] = xmp
    ifd.tagtype[700] = 1
    icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    Image.fromarray(data, "RGB").save(
        os.path.join(META, "georeferenced.tif"), tiffinfo=ifd, icc_profile=icc
    )

    info = PngImagePlugin.PngInfo()
    info.add_text("Description", "ground test frame 4")
    info.add_text("Author", "test range")
    info.add_itxt("Comment", "zenith, cloud free", lang="en")
    info.add_text("Station", "ground-1", zip=True)
    exif = Image.Exif()
    exif[271] = "Acme Aerial"
    exif[272] = "AeroCam 9"
    exif[306] = "2024:05:01 10:00:00"
    gray = pattern(1, np.uint8)
    Image.fromarray(gray, "L").save(
        os.path.join(META, "tagged.png"), pnginfo=info, icc_profile=icc, exif=exif.tobytes()
    )


if __name__ == "__main__":
    main()
