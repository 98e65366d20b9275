"""The package installs the way ``colcon build`` installs an ament_python package, and the files
``ros2 run`` and ``ros2 launch`` resolve end up where they look for them."""

from __future__ import annotations

import ast
import os
import py_compile
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a real colcon build into a temporary prefix: not part of the quick run

PACKAGE = "dmc_mapping"
NODE_EXECUTABLES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")
EXECUTABLES = (*NODE_EXECUTABLES, "dmc-mapping")
#: never part of a source checkout that colcon should see
_NOT_SOURCE = {".venv", ".git", "build", "install", "log", "maps", "out", "bags", ".pytest_cache", ".hypothesis"}


def _copy_source(repo_root: Path, destination: Path) -> Path:
    """Build from a copy so that colcon's build/, install/ and egg-info never touch the working tree."""

    def ignore(directory: str, names: list[str]) -> set[str]:
        ignored = {n for n in names if n in {"__pycache__", ".ruff_cache"} or n.endswith(".egg-info")}
        if Path(directory) == repo_root:
            ignored |= _NOT_SOURCE & set(names)
        return ignored

    target = destination / "src" / PACKAGE
    shutil.copytree(repo_root, target, ignore=ignore)
    return target


@pytest.fixture(scope="module")
def install_prefix(repo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run a real ``colcon build`` into a temporary workspace; return the package's install prefix."""
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.exists():
        pytest.skip(f"colcon is not installed next to {sys.executable}")
    workspace = tmp_path_factory.mktemp("colcon_ws")
    _copy_source(repo_root, workspace)
    result = subprocess.run(
        [
            str(colcon),
            "--log-base", str(workspace / "log"),
            "build",
            "--base-paths", str(workspace / "src"),
            "--build-base", str(workspace / "build"),
            "--install-base", str(workspace / "install"),
        ],
        cwd=workspace,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PATH": f"{colcon.parent}{os.pathsep}{os.environ.get('PATH', '')}"},
    )  # fmt: skip
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"
    prefix = workspace / "install" / PACKAGE  # colcon's default isolated layout
    assert prefix.is_dir(), f"no install prefix at {prefix}"
    return prefix


def _installed_env(prefix: Path) -> dict[str, str]:
    """What ``source install/setup.bash`` sets for this package (colcon's pythonpath/ament hooks)."""
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH", "")) if p)
    return env


def test_executables_land_in_lib_package_dir(install_prefix: Path) -> None:
    lib = install_prefix / "lib" / PACKAGE
    for name in EXECUTABLES:
        executable = lib / name
        assert executable.is_file(), f"{name} is not in {lib}"
        assert os.access(executable, os.X_OK), f"{executable} is not executable"


def test_ament_index_marker_and_share_files(install_prefix: Path) -> None:
    assert (install_prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    share = install_prefix / "share" / PACKAGE
    assert (share / "package.xml").is_file()
    source = install_prefix.parents[1] / "src" / PACKAGE  # the copy that was built
    for name in ("dmc_mapping.yaml", "fastdds_large_frames.xml"):  # the params file and the Fast DDS profile
        assert (share / "config" / name).read_text() == (source / "config" / name).read_text()
    assert (share / "launch" / "dmc_mapping.launch.py").is_file()


def test_ros2_run_resolution_finds_and_runs_the_cli(install_prefix: Path) -> None:
    """Resolve an executable as ``ros2 run`` does (ament index -> prefix -> lib/<package>/<exe>)."""
    code = (
        "from ament_index_python.packages import get_package_prefix, get_package_share_directory\n"
        f"print(get_package_prefix({PACKAGE!r}))\n"
        f"print(get_package_share_directory({PACKAGE!r}))\n"
    )
    env = _installed_env(install_prefix)
    located = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=install_prefix, capture_output=True, text=True, timeout=60
    )
    assert located.returncode == 0, located.stderr
    prefix, share = located.stdout.split()
    assert Path(prefix) == install_prefix
    assert Path(share) == install_prefix / "share" / PACKAGE
    cli = Path(prefix) / "lib" / PACKAGE / "dmc-mapping"
    result = subprocess.run([str(cli), "--help"], env=env, cwd=install_prefix, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "usage: dmc-mapping" in result.stdout


def test_installed_node_entry_points_import_from_the_install(install_prefix: Path) -> None:
    """Each node executable's entry point loads, from the installed copy rather than the source tree."""
    code = (
        "import importlib.metadata as md, sys\n"
        f"dist = md.distribution({PACKAGE!r})\n"
        "eps = {ep.name: ep for ep in dist.entry_points if ep.group == 'console_scripts'}\n"
        "for name in sys.argv[1:]:\n"
        "    main = eps[name].load()\n"
        "    assert callable(main), name\n"
        "    module = sys.modules[eps[name].module]\n"
        "    print(name, module.__file__)\n"
    )
    env = _installed_env(install_prefix)
    # cwd outside the source tree: ``python -c`` puts the working directory first on sys.path.
    result = subprocess.run(
        [sys.executable, "-c", code, *NODE_EXECUTABLES],
        env=env, cwd=install_prefix, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    loaded = dict(line.split(maxsplit=1) for line in result.stdout.splitlines())
    assert set(loaded) == set(NODE_EXECUTABLES)
    for name, module_file in loaded.items():
        assert Path(module_file).is_relative_to(install_prefix), f"{name} was imported from {module_file}"


def test_launch_file_compiles_and_starts_every_node(repo_root: Path, tmp_path: Path) -> None:
    """launch/launch_ros are not installed here, so the launch file is compiled and its node list read."""
    launch_file = repo_root / "launch" / "dmc_mapping.launch.py"
    py_compile.compile(str(launch_file), cfile=str(tmp_path / "launch.pyc"), doraise=True)
    tree = ast.parse(launch_file.read_text())
    nodes = next(
        node.value
        for node in tree.body
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "NODES" for t in node.targets)
    )
    assert set(ast.literal_eval(nodes)) == set(NODE_EXECUTABLES)


def test_installed_mapper_executable_runs(install_prefix: Path, tmp_path: Path) -> None:
    """The installed dmc_mapper_node starts a node (rclpy, parameters) and refuses a bad start cleanly."""
    executable = install_prefix / "lib" / PACKAGE / "dmc_mapper_node"
    result = subprocess.run(
        [str(executable), "--ros-args", "-p", f"map_path:={tmp_path / 'map.db'}", "-p", "strategy:=bogus"],
        env=_installed_env(install_prefix), cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 1, result.stderr
    assert "strategy must be one of" in result.stderr
