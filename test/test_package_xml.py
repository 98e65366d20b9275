"""package.xml declares what the code imports, with keys ``rosdep install`` resolves on Jazzy
(Ubuntu noble), and requirements-ros.txt holds the rest, so a full ROS install gets every
dependency from one of the two. Keys are checked against the rosdistro snapshot in ../shared/data."""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

DEPENDENCY_TAGS = ("depend", "build_depend", "exec_depend", "test_depend", "buildtool_depend")
TARGET_OS, TARGET_RELEASE = "ubuntu", "noble"  # Jazzy's Tier 1 platform
#: rosdep installers whose rules name what to install (the other keys of a rule are OS releases)
INSTALLERS = {"apt", "pip", "source", "homebrew", "dnf", "yum", "pacman", "portage", "apk", "nix", "zypper"}

#: third-party top-level imports -> the package.xml key that provides them; a new import fails the
#: coverage test until it is declared here and in package.xml (or requirements-ros.txt)
IMPORT_KEYS = {
    "numpy": "python3-numpy",
    "cv2": "python3-opencv",
    "PIL": "python3-pil",
    "skimage": "python3-skimage",
    "matplotlib": "python3-matplotlib",
    "tqdm": "python3-tqdm",
    "pymap3d": "python3-pymap3d",
    "faiss": "python3-faiss",
    "torch": "python3-pytorch-pip",
    "torchvision": "python3-torchvision-pip",
    "rosbags": "python3-rosbags-pip",
    "onnxruntime": "python3-onnxruntime-pip",
    "yaml": "python3-yaml",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
}
#: third-party imports a pip requirement of requirements-ros.txt provides
IMPORT_PIP = {"backports": "backports.zstd", "resmem": "resmem", "onnx": "onnx", "openvino": "openvino",
              "nncf": "nncf", "mcap": "mcap", "ray": "ray", "psycopg": "psycopg"}
#: imports that are optional by design (guarded, with a fallback)
OPTIONAL_IMPORTS = {"compression"}  # Python >= 3.14's zstd; backports.zstd before
#: requirements.in entries -> package.xml key (the rest must be in requirements-ros.txt)
REQUIREMENT_KEYS = {
    "torch": "python3-pytorch-pip",
    "torchvision": "python3-torchvision-pip",
    "rosbags": "python3-rosbags-pip",
    "opencv-python-headless": "python3-opencv",
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "scikit-image": "python3-skimage",
    "matplotlib": "python3-matplotlib",
    "tqdm": "python3-tqdm",
    "pymap3d": "python3-pymap3d",
    "faiss-cpu": "python3-faiss",
    "onnxruntime": "python3-onnxruntime-pip",
    "pyyaml": "python3-yaml",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
}
#: requirements.in entries a ROS install has no use for: ROS itself, and developer tools
NOT_FOR_ROS = {"ruff", "import-linter", "colcon-common-extensions"}


def requirement_name(line: str) -> str | None:
    """The project name of a requirements line (None for blanks and comments), lower case."""
    line = line.split("#", 1)[0].strip()
    if not line:
        return None
    return re.split(r"[\s<>=!~;\[]", line, maxsplit=1)[0].lower()


def read_requirements(path: Path) -> set[str]:
    return {name for name in map(requirement_name, path.read_text().splitlines()) if name}


def package_dependencies(package_xml: Path) -> dict[str, str]:
    """key -> tag of every dependency element."""
    root = ET.parse(package_xml).getroot()
    return {element.text.strip(): element.tag for tag in DEPENDENCY_TAGS for element in root.iter(tag)}


def resolves(rule: object, os_name: str = TARGET_OS, release: str = TARGET_RELEASE) -> bool:
    """Whether a rosdep rule installs something on ``os_name``/``release`` (rosdep's lookup order:
    the OS (or ``*``), then the release (or ``*``), then an installer; ``null`` means unavailable)."""

    def installs(value: object, depth: int) -> bool:
        if value is None:
            return False
        if isinstance(value, list):
            return bool(value)
        if not isinstance(value, dict):
            return False
        if INSTALLERS & set(value):
            return any(value.get(name) not in (None, [], {}) for name in INSTALLERS & set(value))
        if depth == 0 and (release in value or "*" in value):
            return installs(value.get(release, value.get("*")), depth + 1)
        return False

    if not isinstance(rule, dict):
        return False
    return installs(rule.get(os_name, rule.get("*")), 0)


def third_party_imports(folder: Path) -> dict[str, str]:
    """top-level module -> one file importing it, for absolute imports outside stdlib and the package."""
    found: dict[str, str] = {}
    for path in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != "dmc_mapping":
                    found.setdefault(top, str(path))
    return found


@pytest.fixture(scope="module")
def rosdistro(shared_data: Path) -> tuple[dict[str, object], set[str]]:
    """The rosdep rules (base + python) and the names of the packages released into Jazzy."""
    folder = shared_data / "rosdistro"
    rules: dict[str, object] = {}
    for name in ("rosdep_base.yaml", "rosdep_python.yaml"):
        rules.update(yaml.safe_load((folder / name).read_text()))
    packages = set((folder / "jazzy_packages.txt").read_text().split())
    return rules, packages


def test_resolver_reads_rosdep_rules_as_rosdep_does() -> None:
    """The resolver itself, on rules shaped like the snapshot's (so a key check cannot pass vacuously)."""
    assert resolves({"ubuntu": ["python3-x"]})
    assert resolves({"ubuntu": {"pip": {"packages": ["x"]}}})
    assert resolves({"*": {"pip": ["x"]}})
    assert resolves({"ubuntu": {"*": ["python3-x"], "focal": None}})
    assert resolves({"ubuntu": {"*": ["python3-x"], "noble": {"pip": ["x"]}}})
    assert not resolves({"ubuntu": {"*": ["python3-x"], "noble": None}})
    assert not resolves({"ubuntu": {"focal": ["python3-x"]}})
    assert not resolves({"debian": ["python3-x"]})
    assert not resolves(None)


def test_every_dependency_resolves_on_jazzy(repo_root: Path, rosdistro: tuple[dict[str, object], set[str]]) -> None:
    rules, packages = rosdistro
    unresolved = [
        f"{key} ({tag})"
        for key, tag in package_dependencies(repo_root / "package.xml").items()
        if key not in packages and not resolves(rules.get(key))
    ]
    assert not unresolved, (
        f"not a Jazzy package nor a rosdep key for {TARGET_OS} {TARGET_RELEASE}: {', '.join(unresolved)}; "
        "use a key from rosdep's base.yaml/python.yaml, or move a pip-only dependency to requirements-ros.txt"
    )


def test_requirements_ros_is_pip_only(repo_root: Path, rosdistro: tuple[dict[str, object], set[str]]) -> None:
    """No ROS wheels or build tools, and nothing rosdep could install (it would be installed twice)."""
    rules, _ = rosdistro
    names = read_requirements(repo_root / "requirements-ros.txt")
    assert names, "requirements-ros.txt lists nothing"
    assert not {n for n in names if n.startswith("ros-") or n.startswith("colcon")}
    declared = set(package_dependencies(repo_root / "package.xml"))
    pip_keys = {f"python3-{n}" for n in names} | {f"python3-{n}-pip" for n in names}
    assert not pip_keys & declared, "a requirements-ros.txt package is also declared in package.xml"
    assert not {key for key in pip_keys if resolves(rules.get(key))}, "requirements-ros.txt has a rosdep-installable package"


def test_every_import_is_declared(repo_root: Path) -> None:
    """What the package (and its tests and launch file) imports comes from package.xml or requirements-ros.txt."""
    declared = set(package_dependencies(repo_root / "package.xml"))
    pip_only = read_requirements(repo_root / "requirements-ros.txt")
    imports = {}
    for folder in ("dmc_mapping", "test", "launch"):
        imports.update(third_party_imports(repo_root / folder))
    local_test_helpers = {path.stem for path in (repo_root / "test").glob("*.py")}
    missing = []
    for module, where in sorted(imports.items()):
        if module in OPTIONAL_IMPORTS or module in local_test_helpers:
            continue
        # ROS packages import under their own name
        covered = IMPORT_PIP[module] in pip_only if module in IMPORT_PIP else IMPORT_KEYS.get(module, module) in declared
        if not covered:
            missing.append(f"{module} (imported in {where})")
    assert not missing, f"undeclared imports: {', '.join(missing)}"


def test_every_pip_requirement_reaches_a_ros_install(repo_root: Path) -> None:
    """Each direct requirement of the pip environment is in package.xml or requirements-ros.txt."""
    declared = set(package_dependencies(repo_root / "package.xml"))
    pip_only = read_requirements(repo_root / "requirements-ros.txt")
    missing = [
        name
        for name in sorted(read_requirements(repo_root / "requirements.in"))
        if not name.startswith("ros-jazzy-") and name not in NOT_FOR_ROS
        and REQUIREMENT_KEYS.get(name) not in declared and name not in pip_only
    ]
    assert not missing, f"requirements.in entries a ROS install would lack: {', '.join(missing)} " \
                        "(add a rosdep key to package.xml, or the pin to requirements-ros.txt)"
