import json
import os

from roboflow4d import rendering


def test_user_vulkan_driver_choice_is_kept(monkeypatch):
    monkeypatch.setenv("VK_ICD_FILENAMES", "/opt/my_icd.json")
    assert rendering.configure_vulkan() == "user"


def test_project_lavapipe_is_selected_without_any_sourcing(monkeypatch, tmp_path):
    lib = tmp_path / "root" / "libvulkan_lvp.so"
    lib.parent.mkdir(parents=True)
    lib.write_bytes(b"")
    (tmp_path / "lvp_icd.json").write_text(json.dumps({"ICD": {"library_path": str(lib)}}))
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)  # restored after the test
    monkeypatch.setenv("LD_LIBRARY_PATH", os.environ.get("LD_LIBRARY_PATH", ""))
    monkeypatch.setenv("ROBOFLOW4D_LAVAPIPE", str(tmp_path))
    monkeypatch.setattr(rendering, "has_gpu_vulkan_driver", lambda: False)
    assert rendering.configure_vulkan() == "lavapipe"
    assert os.environ["VK_ICD_FILENAMES"] == str(tmp_path / "lvp_icd.json")
    assert os.environ["LD_LIBRARY_PATH"].split(os.pathsep)[0] == str(lib.parent)
