"""Each service's README (services/<package>/README.md) is its code rendered
(cellguard.tools.service_docs): the five sections from the main module's docstring, the settings
table from the settings dataclass. A changed docstring or setting without a new rendering fails
here; so does a setting without help text or a section the docstring lacks."""

import dataclasses

import pytest

from cellguard.tools.service_docs import SECTIONS, SERVICES, _load, notes, readme_path, render, settings_rows


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_the_readme_is_the_services_code_rendered(service):
    path = readme_path(service)
    assert path.exists(), f"{path} missing: python -m cellguard.tools.service_docs --write"
    assert path.read_text(encoding="utf-8") == render(service), \
        f"{path} is out of date: python -m cellguard.tools.service_docs --write"


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_every_section_is_documented_and_every_setting_explained(service):
    text = render(service)
    for section in (*SECTIONS, "Configuration"):
        assert f"## {section}\n" in text
    assert "(not documented in the module)" not in text
    cls = _load(SERVICES[service][2])
    rows = {name: help_text for name, _default, help_text in settings_rows(cls)}
    assert set(rows) == {f.name for f in dataclasses.fields(cls)}
    assert not [n for n, h in rows.items() if not h], f"settings without help text in {cls.__name__}"
    for f in dataclasses.fields(cls):
        assert f"| `{f.name}` |" in text


def test_every_service_package_points_to_a_readme_that_exists():
    for service, (package, _main, _settings) in SERVICES.items():
        init = readme_path(service).parent / "__init__.py"
        assert "README.md" in init.read_text(), init
        assert readme_path(service).exists()


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_the_hand_written_notes_beside_a_readme_are_linked_from_it(service):
    text = render(service)
    for name in notes(service):
        assert f"]({name})" in text, name
