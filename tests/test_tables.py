import cv2
import numpy as np
import pandas as pd
import pytest

from common.tables import TableError, board_to_camera, read_corners, write_table
from common.rotations import rodrigues_to_matrix


def test_rodrigues_matches_opencv(rng):
    for r in [np.zeros(3), np.array([1e-10, 0, 0]), *rng.normal(size=(20, 3))]:
        R, _ = cv2.Rodrigues(r)
        np.testing.assert_allclose(rodrigues_to_matrix(r), R, atol=1e-14)


def test_corners_round_trip_and_errors(tmp_path):
    df = pd.DataFrame({"pose": [0, 0], "corner": [0, 1], "X": [0.0, 100.0], "Y": [0.0, 0.0], "Z": [0.0, 0.0],
                       "u": [1 / 3, 2.5], "v": [np.pi, 4.0]})
    write_table(df, tmp_path / "c.csv")
    back = read_corners(tmp_path / "c.csv")
    assert back["u"].iloc[0] == 1 / 3 and back["v"].iloc[0] == np.pi
    df.drop(columns=["v"]).to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(TableError, match="lacks column v"):
        read_corners(tmp_path / "m.csv")
    df2 = df.copy()
    df2.loc[1, "u"] = np.nan
    df2.to_csv(tmp_path / "n.csv", index=False)
    with pytest.raises(TableError, match="NaN"):
        read_corners(tmp_path / "n.csv")
    with pytest.raises(TableError, match="no such"):
        read_corners(tmp_path / "absent.csv")


def test_board_to_camera():
    poses = pd.DataFrame({"pose": [3], "rx": [0.0], "ry": [0.0], "rz": [np.pi / 2], "tx": [1.0], "ty": [2.0], "tz": [3.0]})
    c = pd.DataFrame({"pose": [3], "corner": [0], "X": [1.0], "Y": [0.0], "Z": [0.0], "u": [0.0], "v": [0.0]})
    np.testing.assert_allclose(board_to_camera(poses, c), [[1.0, 3.0, 3.0]], atol=1e-15)
