"""Chessboard corner detection for hyper-hemispherical images (SPEC 6; issue 4).

Two modes: blind (the images and what a user can give: the board, optionally the valid-pixel
region) and seeded (refine the truth plus a random offset: separates detector error from model
error). One job per module, imports pointing down this list:

    images.py         reading an image, its 8-bit copy, a folder of images, the board of a folder
    region.py         which pixels are image: measured from the image, or the user's mask or circle
    grid.py           geometry of a found grid: handedness, spacing, predictions, extension, row check
    edge_model.py     the edge model of a corner (subpix fits it): values and Jacobian, batched
    subpix.py         the edge-model fit of one corner (curved lines, symmetric profile, sigma_px)
    refine.py         subpixel refinement: cornerSubPix windows from the spacing, then subpix
    grow.py           the grow finder (saddle points linked along board edges)
    finders.py        the board finders, one signature, tried in order (FINDERS, search)
    finder_server.py  each image searched in a fresh forked process (the reference for search_fresh)
    orient.py         orientation and ids from handedness and square colours; the border check
    result.py         ImageResult: one image's corners and sigma_px, or the reason there are none
    blind.py          blind detection of one image: find, orient, check, refine
    seeded.py         seeded detection of one image, and the seeds from the truth
    batch.py          many images: a folder (blind) or a rendered data set (blind or seeded)
    tables.py         the corners table (SPEC 6) and the per-image report
    report.py         the detector against truth per zenith bin (CSV + PNG)
    cli.py            `hhcal detect`

To add a board finder: write `finder(img8, board, valid) -> finders.Found` (corners in OpenCV's
order, NaN where the board's span was seen but not the corner; None and a reason when no board)
and put it in finders.FINDERS, in the order it should be tried. The rest (ids, checks, subpixel
refinement, reports) is shared.
"""
from .batch import detect_dataset, detect_images, run_images, scene_board
from .blind import detect_blind, find_grid
from .cli import add_arguments, run
from .finders import FINDERS, Found, search
from .grid import grid_handedness
from .images import DetectError, ImageError, board_from_inner, read_image, to_uint8
from .orient import HANDEDNESS, orient_grid
from .refine import corner_axes, refine_corners
from .region import image_circle_mask, measure_valid, region_rule
from .result import ImageResult
from .seeded import detect_seeded

__all__ = ["DetectError", "FINDERS", "Found", "HANDEDNESS", "ImageError", "ImageResult", "add_arguments",
           "board_from_inner", "corner_axes", "detect_blind", "detect_dataset", "detect_images", "detect_seeded",
           "find_grid", "grid_handedness", "image_circle_mask", "measure_valid", "orient_grid", "read_image", "refine_corners",
           "region_rule", "run", "run_images", "scene_board", "search", "to_uint8"]
