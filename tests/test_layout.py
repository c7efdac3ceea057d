"""receiver/'s layering: each part imports only the parts below it (receiver/__init__.py)."""
import ast
from pathlib import Path

RECEIVER = Path(__file__).resolve().parents[1] / "receiver"

BELOW = {
    "native": set(),
    "geometry": {"native"},
    "camera": {"geometry"},
    "signal": set(),
    "lampdb": set(),
    "image": {"camera", "geometry", "native"},
    "pose": {"geometry", "native"},
    "readout": {"image", "signal"},
    "locate": {"geometry", "camera", "signal", "lampdb", "image", "pose", "readout"},
    "track": {"geometry", "camera", "signal", "lampdb", "image", "pose", "readout", "locate"},
    "simulate": {"signal", "camera", "geometry"},
    "walk": {"signal", "camera", "geometry", "simulate"},
    "eval": {"geometry", "camera", "signal", "lampdb", "image", "pose", "readout", "locate", "track",
             "simulate", "walk"},
    "cli": {"geometry", "camera", "signal", "lampdb", "image", "pose", "readout", "locate", "track",
            "simulate", "walk", "eval"},
}


def part_of(module: str) -> str:
    """The layer of a dotted module name under receiver ('receiver.pose.default' -> 'pose')."""
    return module.split(".")[1]


def receiver_imports(path: Path) -> set[str]:
    """Dotted receiver modules that a file imports (at any depth, lazy imports included)."""
    package = ["receiver", *path.relative_to(RECEIVER).parent.parts]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("receiver.")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module == "receiver":       # from receiver import x: x is the module
                found |= {f"receiver.{a.name}" for a in node.names}
            elif module.startswith("receiver."):
                found.add(module)
    return found


def test_every_module_belongs_to_a_known_layer():
    for path in RECEIVER.rglob("*.py"):
        if path.parent == RECEIVER and path.name == "__init__.py":
            continue
        assert part_of("receiver." + ".".join(path.relative_to(RECEIVER).with_suffix("").parts)) in BELOW, path


def test_no_module_imports_a_higher_layer():
    bad = []
    for path in RECEIVER.rglob("*.py"):
        if path.parent == RECEIVER and path.name == "__init__.py":
            continue
        own = path.relative_to(RECEIVER).parts[0].removesuffix(".py")
        for module in receiver_imports(path):
            if part_of(module) != own and part_of(module) not in BELOW[own]:
                bad.append(f"{path.relative_to(RECEIVER)} imports {module}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_relative_and_lazy_imports():
    # relative imports two levels up, inside a function, as the cli modules write them
    assert receiver_imports(RECEIVER / "cli" / "locate.py") >= {"receiver.locate", "receiver.image.annotate"}
    assert "receiver.pose.types" in receiver_imports(RECEIVER / "pose" / "default.py")


def test_pose_types_import_no_solver():
    """The solvers import the types; the types import no solver (no circle)."""
    assert receiver_imports(RECEIVER / "pose" / "types.py") <= {"receiver.geometry.conic"}
