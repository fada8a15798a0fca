"""`ros2 run` can find the package: scripts/setup installs the ament index marker and
share/deltasync_ros/package.xml into the venv prefix, and the executables sit in
lib/deltasync_ros (what ros2run looks up with ament_index_python)."""

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PREFIX = sys.prefix  # the venv that scripts/setup made


def test_ament_index_python_finds_the_package_in_the_venv():
    code = (
        "import json, ament_index_python as a\n"
        "print(json.dumps({'prefix': a.get_package_prefix('deltasync_ros'),"
        " 'share': a.get_package_share_directory('deltasync_ros'),"
        " 'packages': sorted(a.get_packages_with_prefixes())}))\n"
    )
    env = dict(os.environ, AMENT_PREFIX_PATH=PREFIX)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, (f"{proc.stderr.strip().splitlines()[-1:]}: run scripts/setup "
                                  f"(it installs the ament index entries)")
    import json

    found = json.loads(proc.stdout)
    assert os.path.realpath(found["prefix"]) == os.path.realpath(PREFIX)
    assert "deltasync_ros" in found["packages"]
    package_xml = os.path.join(found["share"], "package.xml")
    root = ET.parse(package_xml).getroot()
    assert root.findtext("name") == "deltasync_ros"
    assert root.findtext("export/build_type") == "ament_python"
    with open(package_xml, "rb") as ours, open(os.path.join(REPO, "package.xml"), "rb") as repo:
        assert ours.read() == repo.read()
    assert os.path.isfile(os.path.join(found["share"], "config", "paper",
                                       "noncollab_vicsek_n5.yaml"))


def test_ros2_run_would_find_the_executables():
    # ros2run: <prefix>/lib/<package>/<executable>, a file that is executable
    lib = os.path.join(PREFIX, "lib", "deltasync_ros")
    for exe in ("agent_node", "supervisor_node", "deltasync"):
        path = os.path.join(lib, exe)
        assert os.path.isfile(path) and os.access(path, os.X_OK), path
    proc = subprocess.run([os.path.join(lib, "deltasync"), "--version"], capture_output=True,
                          text=True)
    assert proc.returncode == 0 and proc.stdout.startswith("deltasync ")
