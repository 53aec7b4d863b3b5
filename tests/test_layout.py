"""The package layout: each package imports only the packages above it in the dependency order
(docs/architecture.md), counting imports inside functions too."""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src'
ORDER = ('opted_interfaces', 'opted_common', 'opted_sim', 'opted_control', 'opted_teacher',
         'opted_student', 'opted_trainer')


def imported_packages(path: Path) -> set[str]:
    """The top-level `opted_*` packages a module imports, anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found.update(n.split('.')[0] for n in names if n.startswith('opted_'))
    return found


def layering_violations(src: Path = SRC) -> list[str]:
    out = []
    for package in ORDER[1:]:
        allowed = set(ORDER[:ORDER.index(package) + 1])
        for path in sorted((src / package / package).rglob('*.py')):
            for name in sorted(imported_packages(path) - allowed):
                out.append(f'{path.relative_to(src)} imports {name}')
    return out


def test_every_project_package_is_in_the_order():
    on_disk = {p.name for p in SRC.iterdir() if (p / 'package.xml').is_file()}
    assert on_disk == set(ORDER)


def test_no_package_imports_a_package_below_it():
    assert layering_violations() == []


def test_the_check_sees_an_import_inside_a_function(tmp_path):
    module = tmp_path / 'opted_sim' / 'opted_sim' / 'm.py'
    module.parent.mkdir(parents=True)
    module.write_text('def f():\n    from opted_teacher.policy import load_teacher\n'
                      '    import opted_common.atomic\n')
    assert layering_violations(tmp_path) == ['opted_sim/opted_sim/m.py imports opted_teacher']
