"""The Parameters tab: every value of the profile as a control, in the layouts of docs/references.md [1] section 4.

Scalars are sliders in display units over the range of their definition (a number box where the range
spans decades, a dropdown for choices); tables of up to 7 values (per gear, per plane) are a slider per
element; curves (detent and pre-sync tables) are a preview chart, the knot positions and forces as text
rows, and a slider per knot force. Every change goes through `PanelHost.edit`; an edit the validator
refuses puts the control back to the profile's value.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from physics import GATE_LAYOUTS, LAYOUT_NAMES
from profiles import GEAR_NAMES, Profile

from .layout import LAYOUTS, TABLE_LABELS, Control, control_for, format_table, parse_table, spec_of
from .plots import curve_preview, show_curve

if TYPE_CHECKING:
    from .panel_host import PanelHost

CURVE_TITLES = {
    "linkage.outer_detent_position": ("Outer detent (knob travel)", "knob travel [mm]"),
    "inner.detent_position": ("Inner detent (sleeve travel)", "sleeve travel [mm]"),
    "sync.presync_position": ("Pre-sync force (sleeve travel)", "sleeve travel [mm]"),
    "curve.position": ("Extra force over travel", "travel [mm]"),
}


def shift_options(profile: Profile) -> list[str]:
    """Shifts offered for a profile's gate: from neutral into each gear, between neighbouring forward gears
    both ways, R-1 and 1-R where both exist, and the profile's own shift."""
    layout = GATE_LAYOUTS[LAYOUT_NAMES[int(profile.gate["gate.layout"])]]
    gears = [g for g in GEAR_NAMES[1:] if any(g in plane for plane in layout)]
    forward = [g for g in gears if g != "R"]
    out = [f"{a}-{b}" for a, b in zip(forward, forward[1:], strict=False)]
    out += [f"{b}-{a}" for a, b in zip(forward, forward[1:], strict=False)]
    out += [f"N-{g}" for g in gears]
    if "R" in gears and "1" in gears:
        out += ["1-R", "R-1"]
    if profile.shift not in out:
        out.insert(0, profile.shift)
    return out


class ParamsPanel:
    """The controls of one client's profile, rebuilt when the profile (or its kind) changes."""

    def __init__(self, session: PanelHost, container: viser.GuiTabHandle):
        self._session = session
        self._gui = session.client.gui
        self._container = container
        self._root: viser.GuiFolderHandle | None = None
        # name -> (control, refresher) pairs: each puts the profile's current value into its control
        self._refreshers: dict[str, list[tuple[object, Callable[[Profile], None]]]] = {}
        with container:
            self._gui.add_markdown(
                "Values in display units; hover a label for its name, SI unit, range and meaning. "
                "Changes simulate at once."
            )
            self.problems = self._gui.add_html("", visible=False)

    # ------------------------------------------------------------------ building

    def rebuild(self, profile: Profile) -> None:
        """Replace every control by those of `profile`'s kind, showing its values."""
        if self._root is not None:
            self._root.remove()
        self._refreshers = {}
        gui = self._gui
        with self._container:
            self._root = gui.add_folder(None)
        with self._root:
            for folder in LAYOUTS[profile.kind]:
                first = next((n.split(".", 1)[0] for n in folder.names if "." in n), "")
                with gui.add_folder(folder.title, expand_by_default=folder.expanded):
                    for name in folder.names:
                        # Names of another group than the folder's first say which: "inner mass", "driveline ..."
                        self._add(name, profile, with_group="." in name and not name.startswith(first + "."))
                    for pos, force in folder.curves:
                        self._add_curve(pos, force, profile)

    def refresh(self, profile: Profile, names: list[str] | None = None, skip: object | None = None) -> None:
        """Show `profile`'s values in the controls of `names` (or of every name), except the control `skip`
        (the one the user is moving: setting it back from here would fight a drag)."""
        for name in self._refreshers if names is None else names:
            for control, refresh in self._refreshers.get(name, ()):
                if control is not skip:
                    refresh(profile)

    def _register(self, name: str, control: object, refresh: Callable[[Profile], None]) -> None:
        self._refreshers.setdefault(name, []).append((control, refresh))

    def _apply(self, updates: dict[str, Any], source: object) -> None:
        """Edit through the session; on refusal put the controls back (the source too)."""
        if not self._session.edit(updates, source):
            self.refresh(self._session.state.profile, list(updates))

    def _add(self, name: str, profile: Profile, with_group: bool = False) -> None:
        gui = self._gui
        if name == "shift":
            handle = gui.add_dropdown(
                "shift",
                shift_options(profile),
                initial_value=profile.shift,
                hint="shift of the profile: A-B (the rig and `simulate` start with it)",
            )
            self._bind(handle, lambda: {"shift": handle.value})
            self._register(name, handle, lambda p: _set(handle, p.shift, options=shift_options(p)))
            return
        if name == "engaged_gear":
            handle = gui.add_dropdown(
                "engaged gear",
                GEAR_NAMES,
                initial_value=profile.engaged_gear,
                hint="gear engaged when the rig starts rendering the profile",
            )
            self._bind(handle, lambda: {"engaged_gear": handle.value})
            self._register(name, handle, lambda p: _set(handle, p.engaged_gear))
            return
        spec = spec_of(profile.kind, name)
        value = np.asarray(profile.all_values()[name])
        label = spec.name.replace(".", " ").replace("_", " ") if with_group else None
        if spec.shape == ():
            self._add_scalar(name, control_for(spec, label=label), float(value), None)
            return
        labels = TABLE_LABELS.get(spec.shape[0], tuple(str(i) for i in range(spec.shape[0])))
        base = control_for(spec, label=label)
        with gui.add_folder(f"{base.label} per {'gear' if spec.shape[0] == 7 else 'plane'}", expand_by_default=False):
            for i, label in enumerate(labels):
                self._add_scalar(name, control_for(spec, label=label), float(value[i]), i)

    def _add_scalar(self, name: str, c: Control, value: float, index: int | None) -> Any:
        gui = self._gui
        spec = c.spec
        if c.widget == "dropdown":
            choices = spec.choices or ()
            handle = gui.add_dropdown(c.label, choices, initial_value=choices[int(value)], hint=c.hint)
            self._bind(handle, lambda: {name: handle.value})
            self._register(name, handle, lambda p: _set(handle, choices[int(_element(p, name, index))]))
            return handle
        shown = min(max(c.to_display(value), c.lower), c.upper)
        if c.widget == "number":
            handle = gui.add_number(c.label, shown, min=c.lower, max=c.upper, hint=c.hint)
        else:
            handle = gui.add_slider(c.label, c.lower, c.upper, c.step, shown, hint=c.hint)

        def updates() -> dict[str, Any]:
            si = c.to_si(handle.value)
            if spec.integer:
                si = float(round(si))
            if index is None:
                return {name: si}
            row = [float(v) for v in np.asarray(self._session.state.profile.all_values()[name])]
            row[index] = si
            return {name: row}

        self._bind(handle, updates)
        self._register(
            name, handle, lambda p: _set(handle, min(max(c.to_display(_element(p, name, index)), c.lower), c.upper))
        )
        return handle

    def _add_curve(self, pos_name: str, force_name: str, profile: Profile) -> None:
        gui = self._gui
        title, x_label = CURVE_TITLES.get(pos_name, (pos_name, "position"))
        pos_spec, force_spec = spec_of(profile.kind, pos_name), spec_of(profile.kind, force_name)
        _, pscale = pos_spec.display_unit()
        funit, fscale = force_spec.display_unit()
        values = profile.all_values()
        with gui.add_form(title, expand_by_default=False) as form:
            preview = curve_preview(gui, title, x_label, f"force [{funit}]")
            pos_text = gui.add_text(
                f"knots [{pos_spec.display_unit()[0]}]",
                format_table(values[pos_name], pscale),
                hint=control_for(pos_spec).hint + "; comma-separated, strictly increasing",
            )
            force_text = gui.add_text(
                f"forces [{funit}]",
                format_table(values[force_name], fscale),
                hint=control_for(force_spec).hint + "; comma-separated, one per knot",
            )
            apply = gui.add_button("Apply table", hint="validate and use both rows (Enter in a row does the same)")
            with gui.add_folder("force at each knot", expand_by_default=False):
                knot_sliders = [
                    self._add_scalar(
                        force_name,
                        control_for(force_spec, label=_knot_label(x, pos_spec)),
                        float(values[force_name][i]),
                        i,
                    )
                    for i, x in enumerate(np.asarray(values[pos_name]))
                ]

        @apply.on_click
        def _(_: viser.GuiEvent) -> None:
            form.submit()

        @form.on_submit
        def _(_: viser.GuiEvent) -> None:
            rows = {pos_name: parse_table(pos_text.value, pscale), force_name: parse_table(force_text.value, fscale)}
            self._apply(rows, source=None)  # the text rows are redrawn formatted

        def refresh(p: Profile) -> None:
            v = p.all_values()
            show_curve(preview, np.asarray(v[pos_name]) * pscale, np.asarray(v[force_name]) * fscale)
            _set(pos_text, format_table(v[pos_name], pscale))
            _set(force_text, format_table(v[force_name], fscale))
            for handle, x in zip(knot_sliders, np.asarray(v[pos_name]), strict=True):
                label = control_for(force_spec, label=_knot_label(x, pos_spec)).label
                if handle.label != label:
                    handle.label = label

        refresh(profile)
        self._register(pos_name, form, refresh)
        self._register(force_name, form, refresh)

    def _bind(self, handle: Any, updates: Callable[[], dict[str, Any]]) -> None:
        """Edit with `updates()` when the user changes `handle` (changes made from Python are ignored)."""

        @handle.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is None:
                return
            self._apply(updates(), handle)

    # ------------------------------------------------------------------ problems

    def show_problems(self, html_text: str | None) -> None:
        """Show the validator's findings above the controls (None hides them)."""
        if html_text is None:
            self.problems.visible = False
        else:
            self.problems.content = html_text
            self.problems.visible = True


def _knot_label(x: float, pos_spec) -> str:
    unit, scale = pos_spec.display_unit()
    return f"at {x * scale:.4g} {unit}"


def _element(profile: Profile, name: str, index: int | None) -> float:
    v = np.asarray(profile.all_values()[name])
    return float(v if index is None else v[index])


def _set(handle: Any, value: Any, options: list[str] | None = None) -> None:
    """Set a control from Python (its callbacks see `client None` and ignore it)."""
    if options is not None and tuple(options) != tuple(handle.options):
        handle.options = options
    if handle.value != value:
        handle.value = value
