"""The frontend on a distorted camera: RANSAC on undistorted normalised points (as OpenVINS).

On a EuRoC-layout fixture (radial-tangential, k1 = -0.28) read through `vo-data convert`, the
epipolar test on pinhole-normalised distorted points rejects correct tracks near the borders;
undistorting first (OpenCV's undistortPoints) keeps them.
"""

from __future__ import annotations

import pytest

from vo_data import store
from vo_data.datasets.camera import CameraModel


@pytest.fixture(scope="module")
def euroc_store(tmp_path_factory) -> str:
    from vo_data.stages.convert_real import convert_real
    from vo_data.synth.datasets import DatasetSynthConfig, write_dataset_synth

    root = tmp_path_factory.mktemp("euroc_frontend")
    write_dataset_synth(root / "raw", DatasetSynthConfig("euroc", duration_s=2.0, imu_noise=False), progress=False)
    url = str(root / "s.zarr")
    assert not convert_real(root / "raw", url, show_progress=False).failures
    return url


def _ransac_losses(url: str, undistorted: bool) -> tuple[int, int]:
    from vo_rl.frontend import KLTFrontend, load_frontend_preset

    g = store.open_store(url)["EuRoC/cam0/FX_01_fixture"]
    cam = CameraModel.from_attrs(g.attrs["camera_model"])
    cfg, params = load_frontend_preset("configs/frontend/euroc.yaml")
    fe = KLTFrontend(cfg, cam.K, cam.undistort if undistorted else None)
    lost = seen = 0
    for img in g["images/nominal"][:]:
        r = fe.update(img, params)
        lost, seen = lost + r.n_lost_ransac, seen + r.N_ransac
    return lost, seen


def test_undistorted_ransac_keeps_correct_tracks(euroc_store):
    lost_pinhole, seen = _ransac_losses(euroc_store, False)
    lost_undistorted, seen_u = _ransac_losses(euroc_store, True)
    assert seen > 1000 and seen_u > 1000
    # measured: 197 of 6681 (2.9 %) without, 61 of 6859 (0.9 %) with undistortion
    assert lost_undistorted / seen_u < 0.5 * lost_pinhole / seen
    assert lost_undistorted / seen_u < 0.02
