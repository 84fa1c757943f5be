"""Background images: map_server yamls, an image beside its yaml, the shipped datasets' images, the ATC comment."""

from __future__ import annotations

import numpy as np
import pytest

from bayes_cliff.data.background import KNOWN_BACKGROUNDS, Background, read_background
from bayes_cliff.errors import InputError
from tests.conftest import need

Image = pytest.importorskip("PIL.Image")


def test_background_from_yaml_and_png(tmp_path):
    Image.fromarray(np.arange(12, dtype=np.uint8).reshape(3, 4)).save(tmp_path / "grid.png")
    (tmp_path / "grid.yaml").write_text("image: grid.png\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n")
    bg = read_background(tmp_path / "grid.yaml")
    assert isinstance(bg, Background)
    assert bg.image.shape == (3, 4) and bg.extent == (-1.0, 1.0, 2.0, 3.5)
    np.testing.assert_array_equal(bg.image, np.arange(12).reshape(3, 4))  # as stored: row 0 is the top
    assert read_background(tmp_path / "grid.png").extent == (-1.0, 1.0, 2.0, 3.5)  # the yaml beside it
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "lone.png")
    with pytest.raises(InputError, match="unknown extent"):
        read_background(tmp_path / "lone.png")
    (tmp_path / "bad.yaml").write_text("image: grid.png\nresolution: fine\norigin: [0, 0, 0]\n")
    with pytest.raises(InputError, match="row 2, column resolution"):
        read_background(tmp_path / "bad.yaml")


def test_yaml_whose_image_is_missing_uses_the_image_beside_it(tmp_path):
    Image.fromarray(np.full((2, 5), 200, np.uint8)).save(tmp_path / "hall.png")
    (tmp_path / "hall.yaml").write_text("image: elsewhere/hall.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n")
    bg = read_background(tmp_path / "hall.yaml")
    assert bg.image.shape == (2, 5) and bg.extent == pytest.approx((0.0, 0.5, 0.0, 0.2))
    (tmp_path / "none.yaml").write_text("image: none.png\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n")
    with pytest.raises(InputError, match="not found"):
        read_background(tmp_path / "none.yaml")
    (tmp_path / "short.yaml").write_text("image: hall.png\nresolution: 0.1\n")
    with pytest.raises(InputError, match="no 'origin' key"):
        read_background(tmp_path / "short.yaml")


def test_known_names_and_the_atc_comment(tmp_path):
    Image.fromarray(np.zeros((4, 6), np.uint8)).save(tmp_path / "thor1.png")
    assert read_background(tmp_path / "thor1.png").extent == KNOWN_BACKGROUNDS["thor1.png"]
    # the ATC JPEG comment: origin and pixel size in millimetres
    Image.fromarray(np.zeros((10, 20), np.uint8)).save(tmp_path / "plan.jpg",
                                                       comment=b"xmin -60000 ymin -40000 xres 100 yres 100")
    bg = read_background(tmp_path / "plan.jpg")
    assert bg.image.shape == (10, 20) and bg.extent == pytest.approx((-60.0, -58.0, -40.0, -39.0))


def test_not_a_file_or_not_an_image(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_background(tmp_path / "missing.png")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(InputError, match="not an image"):
        read_background(tmp_path / "text.png")


@pytest.mark.realdata
def test_real_backgrounds(data_dir):
    for rel, extent in [("atc/atc-occupancy.yaml", (-60.0, 80.0, -40.0, 20.0)),
                        ("atc/atc-map.jpg", (-60.0, 80.0, -40.0, 20.0)),
                        ("thor1/thor1.png", (-11.0, 12.0, -10.0, 13.5))]:
        bg = read_background(need(data_dir / rel))
        assert bg.extent == pytest.approx(extent) and bg.image.ndim in (2, 3)
    assert read_background(data_dir / "atc/atc-occupancy.yaml").image.shape == (1200, 2800)
