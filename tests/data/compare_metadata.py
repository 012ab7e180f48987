"""Checks that a restored image kept its input's metadata, with tools other than svdeblur.

    python3 tests/data/compare_metadata.py INPUT OUTPUT

TIFF: rasterio (GDAL) must see the same CRS, transform, nodata and dataset tags; tifffile the
same values of the GeoTIFF, GDAL, descriptive, XMP and ICC tags and the same EXIF and GPS
directories; `Software` must name svdeblur. PNG: Pillow must see the same ICC profile, EXIF and
text chunks. Prints what differs and exits 1 if anything does.
"""

import sys

KEPT_TAGS = [270, 271, 272, 306, 700, 33550, 33922, 34264, 34675, 34735, 34736, 34737, 42112,
             42113]


def compare_tiff(src, dst, problems):
    import rasterio
    import tifffile

    with rasterio.open(src) as a, rasterio.open(dst) as b:
        if a.crs != b.crs:
            problems.append(f"CRS {a.crs} != {b.crs}")
        if a.transform != b.transform:
            problems.append(f"transform {a.transform} != {b.transform}")
        if a.nodata != b.nodata:
            problems.append(f"nodata {a.nodata} != {b.nodata}")
        # TIFF requires XResolution, YResolution and ResolutionUnit: the writer adds them (1/1,
        # no unit) when the input has none, which loses nothing.
        added = {"TIFFTAG_XRESOLUTION", "TIFFTAG_YRESOLUTION", "TIFFTAG_RESOLUTIONUNIT"}
        ta = {k: v for k, v in a.tags().items() if k != "TIFFTAG_SOFTWARE"}
        tb = {k: v for k, v in b.tags().items() if k != "TIFFTAG_SOFTWARE"
              and (k in ta or k not in added)}
        if ta != tb:
            problems.append(f"GDAL tags {ta} != {tb}")
        if a.crs is None:
            problems.append("the input has no CRS: nothing was tested")
    with tifffile.TiffFile(src) as a, tifffile.TiffFile(dst) as b:
        pa, pb = a.pages[0].tags, b.pages[0].tags
        present = 0
        for code in KEPT_TAGS:
            if code not in pa:
                continue
            present += 1
            if code not in pb:
                problems.append(f"tag {code} ({pa[code].name}) is missing")
            elif pa[code].value != pb[code].value:
                problems.append(f"tag {code} ({pa[code].name}): {pa[code].value!r} != "
                                f"{pb[code].value!r}")
        for code in (34665, 34853):
            if code in pa:
                present += 1
                if code not in pb:
                    problems.append(f"{pa[code].name} directory is missing")
                elif pa[code].value != pb[code].value:
                    problems.append(f"{pa[code].name}: {pa[code].value} != {pb[code].value}")
        software = pb[305].value if 305 in pb else None
        if not (isinstance(software, str) and software.startswith("svdeblur ")):
            problems.append(f"Software is {software!r}, not 'svdeblur <version>'")
        if present < 10:
            problems.append(f"only {present} of the kept tags are in the input")


def compare_png(src, dst, problems):
    from PIL import Image

    with Image.open(src) as a, Image.open(dst) as b:
        a.load()
        b.load()
        if a.info.get("icc_profile") != b.info.get("icc_profile"):
            problems.append("ICC profile differs")
        ea, eb = dict(a.getexif()), dict(b.getexif())
        if ea != eb:
            problems.append(f"EXIF {ea} != {eb}")
        texts_a = {k: str(v) for k, v in a.text.items() if k != "Software"}
        texts_b = {k: str(v) for k, v in b.text.items() if k != "Software"}
        if texts_a != texts_b:
            problems.append(f"text chunks {texts_a} != {texts_b}")
        if not b.text.get("Software", "").startswith("svdeblur "):
            problems.append(f"Software is {b.text.get('Software')!r}")
        if not (ea and texts_a and a.info.get("icc_profile")):
            problems.append("the input lacks EXIF, text or ICC: nothing was tested")


def main():
    src, dst = sys.argv[1], sys.argv[2]
    problems = []
    if src.lower().endswith((".tif", ".tiff")):
        compare_tiff(src, dst, problems)
    else:
        compare_png(src, dst, problems)
    for p in problems:
        print(p)
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
