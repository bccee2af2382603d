import numpy as np
import pytest
import yaml

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import (
    Calibration,
    format_kitti_velo_to_cam,
    format_ros_static_tf,
    format_urdf_joint,
    read_calibration,
    read_camera_yaml,
    read_kitti_object_calib,
    read_kitti_raw_calib,
    read_kitti_txt,
    write_calibration,
)
from fusionloc.calib.transforms import from_rotvec, invert
from fusionloc.errors import FormatError

CAMERA = CameraModel("pinhole", 1280, 720, np.array([[700.0, 0, 640], [0, 700, 360], [0, 0, 1]]),
                     np.array([-0.17, 0.025, 0.001, -0.0005, 0.0]))
T = from_rotvec([0.1, -0.2, 0.05], [0.1, -0.3, -0.05])


def test_calibration_yaml_round_trip(tmp_path):
    calib = Calibration(T, CAMERA, score=12.5, uncertainty={"rotation_deg": [0.01, 0.02, 0.01]},
                        extra={"per_frame_scores": [1.0, 2.0]})
    path = tmp_path / "calib.yaml"
    write_calibration(path, calib)
    data = yaml.safe_load(path.read_text())
    assert np.allclose(data["translation_m"], T[:3, 3]) and len(data["quaternion_xyzw"]) == 4
    assert data["provenance"]["tool"] == "fusionloc"
    back = read_calibration(path)
    np.testing.assert_allclose(back.T_cam_lidar, T, atol=1e-12)
    np.testing.assert_allclose(back.camera.distortion, CAMERA.distortion)
    assert back.score == 12.5 and back.extra["per_frame_scores"] == [1.0, 2.0]
    assert not list(tmp_path.glob(".*tmp"))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("T_cam_lidar"), "missing field 'T_cam_lidar'"),
        (lambda d: d.__setitem__("T_cam_lidar", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "'T_cam_lidar' must have shape"),
        (lambda d: d["T_cam_lidar"][0].__setitem__(0, 2.0), "not orthonormal"),
        (lambda d: d["T_cam_lidar"][0].__setitem__(3, float("nan")), "NaN"),
        (lambda d: d["camera"].pop("K"), "missing field 'K'"),
        (lambda d: d.__setitem__("translation_m", [9, 9, 9]), "'translation_m' disagrees"),
        (lambda d: d["camera"].__setitem__("distortion", [0.1, 0.2]), "expects 5 coefficients"),
    ],
)
def test_calibration_yaml_bad_fields_are_named(tmp_path, mutate, message):
    path = tmp_path / "calib.yaml"
    write_calibration(path, Calibration(T, CAMERA))
    data = yaml.safe_load(path.read_text())
    mutate(data)
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(FormatError, match=message) as err:
        read_calibration(path)
    assert str(path) in str(err.value)


def test_malformed_yaml_names_file(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("T_cam_lidar: [[1, 0\n  camera: {")
    with pytest.raises(FormatError, match="invalid YAML") as err:
        read_calibration(path)
    assert "broken.yaml" in str(err.value)
    with pytest.raises(FormatError, match="not found"):
        read_calibration(tmp_path / "absent.yaml")


def test_ros_camera_info_yaml(tmp_path):
    path = tmp_path / "left.yaml"
    path.write_text(
        "image_width: 1280\nimage_height: 720\ncamera_name: zed_left\n"
        "camera_matrix: {rows: 3, cols: 3, data: [700, 0, 640, 0, 701, 360, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [-0.17, 0.025, 0.001, -0.0005, 0]}\n"
        "rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
        "projection_matrix: {rows: 3, cols: 4, data: [700, 0, 640, 0, 0, 701, 360, 0, 0, 0, 1, 0]}\n")
    cam = read_camera_yaml(path)
    assert cam.size == (1280, 720) and cam.K[1, 1] == 701 and cam.distortion[0] == -0.17
    path.write_text(path.read_text().replace("plumb_bob", "rational_polynomial"))
    with pytest.raises(FormatError, match="distortion_model"):
        read_camera_yaml(path)
    path.write_text("image_width: 1280\nimage_height: 720\n")
    with pytest.raises(FormatError, match="missing field 'camera_matrix'"):
        read_camera_yaml(path)


def test_opencv_filestorage_yaml(tmp_path):
    import cv2

    path = tmp_path / "cam.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0.0, 0.0, 0.01]]))
    fs.release()
    cam = read_camera_yaml(path)
    assert cam.size == (640, 480) and cam.distortion[4] == pytest.approx(0.01)


def test_kitti_object_calib_real(kitti_dir):
    camera, T_cam_lidar = read_kitti_object_calib(kitti_dir / "calib" / "000001.txt", 1242, 375)
    raw = read_kitti_txt(kitti_dir / "calib" / "000001.txt")
    P2 = raw["P2"].reshape(3, 4)
    np.testing.assert_allclose(camera.K, P2[:, :3])
    # camera 2 sits about 6 cm left of camera 0: the offset K^-1 P2[:,3] is folded into T_cam_lidar
    offset = np.linalg.solve(P2[:, :3], P2[:, 3])
    assert abs(offset[0]) > 0.03


def test_kitti_raw_calib_with_colons_in_calib_time(tmp_path):
    v = tmp_path / "calib_velo_to_cam.txt"
    v.write_text("calib_time: 15-Mar-2012 11:37:16\nR: 7.533745e-03 -9.999714e-01 -6.166020e-04 "
                 "1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02\n"
                 "T: -4.069766e-03 -7.631618e-02 -2.717806e-01\ndelta_f: 0 0\ndelta_c: 0 0\n")
    c = tmp_path / "calib_cam_to_cam.txt"
    c.write_text("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
                 "R_rect_00: 1 0 0 0 1 0 0 0 1\nS_rect_02: 1242 375\n"
                 "P_rect_02: 721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884\n")
    camera, T_cam_lidar = read_kitti_raw_calib(v, c)
    assert read_kitti_txt(v)["calib_time"] == "15-Mar-2012 11:37:16"
    assert camera.size == (1242, 375)
    K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    offset = np.linalg.solve(K, [44.85728, 0.2163791, 0.002745884])
    np.testing.assert_allclose(T_cam_lidar[:3, 3], offset + [-4.069766e-03, -7.631618e-02, -2.717806e-01])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n", "'P2' must have shape"),
        ("P2: 700 0 600 0 0 700 170 0 0 0 1 0\nTr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n", "missing field 'R0_rect'"),
        ("P2: 700 0 600 0 0 700 170 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\n"
         "Tr_velo_to_cam: 2 0 0 0 0 1 0 0 0 0 1 0\n", "not orthonormal"),
        ("P2 700 0 600\n", "expected 'key: values'"),
        ("P2: 700 0 abc 0 0 700 170 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\n"
         "Tr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n", "'P2' must be numbers"),
    ],
)
def test_kitti_bad_files(tmp_path, text, message):
    path = tmp_path / "000000.txt"
    path.write_text(text)
    with pytest.raises(FormatError, match=message) as err:
        read_kitti_object_calib(path, 1242, 375)
    assert "000000.txt" in str(err.value)


def test_exports_name_frames_and_invert():
    calib = Calibration(T, CAMERA, lidar_frame="velodyne", camera_frame="zed_left_optical")
    tf_lines = format_ros_static_tf(calib)
    assert "velodyne zed_left_optical" in tf_lines and "--child-frame-id zed_left_optical" in tf_lines
    ros1 = [line for line in tf_lines.splitlines() if line.startswith("rosrun")][0].split()
    xyz = np.array([float(v) for v in ros1[3:6]])
    np.testing.assert_allclose(xyz, invert(T)[:3, 3], atol=1e-6)
    urdf = format_urdf_joint(calib)
    assert '<parent link="velodyne"/>' in urdf and '<child link="zed_left_optical"/>' in urdf
    kitti = format_kitti_velo_to_cam(calib)
    R = np.array([float(v) for v in kitti.splitlines()[1].split()[1:]]).reshape(3, 3)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
