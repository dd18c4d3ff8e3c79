"""The Profile tab: open (library or file), new from a library entry, rename, save, download, compare."""

from __future__ import annotations

import html
from pathlib import Path
from typing import TYPE_CHECKING

import viser

from physics.errors import ProfileError
from profiles import MAX_PROFILE_BYTES, Profile, library_names, parse_profile, resolve_profile

from .plots import table_html

if TYPE_CHECKING:
    from .panel_host import PanelHost


def parse_upload(upload: viser.UploadedFile) -> Profile:
    """A profile from an uploaded file; raises `ProfileError` naming the file and the field."""
    if not upload.name.lower().endswith(".json"):
        raise ProfileError([_problem(upload.name, "a profile file ends in .json")])
    if len(upload.content) > MAX_PROFILE_BYTES:
        raise ProfileError(
            [_problem(upload.name, f"{len(upload.content)} bytes is larger than the limit of {MAX_PROFILE_BYTES}")]
        )
    return parse_profile(upload.content)


def _problem(where: str, message: str):
    from physics.errors import Problem

    return Problem(where, message)


class ProfilePanel:
    """Which profile a client works on, and what it can do with it, in the current GUI container."""

    def __init__(self, session: PanelHost):
        self._session = session
        gui = session.client.gui
        self.info = gui.add_html("")
        names = library_names()
        start = session.state.profile.id if session.state.profile.id in names else names[0]
        with gui.add_folder("Open"):
            self.library = gui.add_dropdown(
                "library", names, initial_value=start, hint="the stock profiles shipped with shiftfeel"
            )
            self.open = gui.add_button("Open library profile")
            self.upload = gui.add_upload_button("Open a profile file (.json)", mime_type="application/json")
        with gui.add_folder("New, rename, save", expand_by_default=False):
            self.new_id = gui.add_text("id", "", hint="1-64 lower-case letters, digits, '.', '_' or '-'")
            self.new_name = gui.add_text("name", "", hint="the name shown on rigs and in lists")
            self.create = gui.add_button(
                "New from the library entry above", hint="a copy of the chosen library profile under this id and name"
            )
            self.rename = gui.add_button("Rename this profile", hint="give the current profile this id and name")
            self.save = gui.add_button("Save on the studio's disk", hint="writes ID.json into the studio's save folder")
            self.download = gui.add_button("Download JSON")
        with gui.add_folder("Compare", expand_by_default=False):
            self.compare_with = gui.add_dropdown("compare with", names, initial_value=names[0])
            self.compare = gui.add_button("Compare with library profile")
            self.compare_upload = gui.add_upload_button("Compare with a file (.json)", mime_type="application/json")
            self.compare_clear = gui.add_button("Stop comparing", color="gray")
        self.refresh()

        @self.open.on_click
        def _(_: viser.GuiEvent) -> None:
            self._open_library(self.library.value)

        @self.upload.on_upload
        def _(_: viser.GuiEvent) -> None:
            upload = self.upload.value
            try:
                profile = parse_upload(upload)
            except ProfileError as e:
                self._session.user_error(f"Cannot open {upload.name}", e)
                return
            self._session.open_profile(profile, f"file {upload.name}")

        @self.create.on_click
        def _(_: viser.GuiEvent) -> None:
            self._new(resolve_profile(self.library.value), f"new from library {self.library.value}", True)

        @self.rename.on_click
        def _(_: viser.GuiEvent) -> None:
            self._new(self._session.state.profile, None, False)

        @self.save.on_click
        def _(_: viser.GuiEvent) -> None:
            self._save()

        @self.download.on_click
        def _(event: viser.GuiEvent) -> None:
            profile = self._session.state.profile
            self._session.client.send_file_download(
                f"{profile.id}.json", profile.to_json().encode(), save_immediately=True
            )

        @self.compare.on_click
        def _(_: viser.GuiEvent) -> None:
            name = self.compare_with.value
            self._session.set_compare(resolve_profile(name), name)

        @self.compare_upload.on_upload
        def _(_: viser.GuiEvent) -> None:
            upload = self.compare_upload.value
            try:
                profile = parse_upload(upload)
            except ProfileError as e:
                self._session.user_error(f"Cannot compare with {upload.name}", e)
                return
            self._session.set_compare(profile, upload.name)

        @self.compare_clear.on_click
        def _(_: viser.GuiEvent) -> None:
            self._session.set_compare(None)

    def _open_library(self, name: str) -> None:
        self._session.open_profile(resolve_profile(name), f"library {name}")

    def _new(self, base: Profile, source: str | None, as_new: bool) -> None:
        data = base.to_dict()
        data["id"] = self.new_id.value.strip()
        data["name"] = self.new_name.value.strip() or base.name
        try:
            profile = parse_profile(data)
        except ProfileError as e:
            self._session.user_error("Profile refused", e)
            return
        if as_new:
            self._session.open_profile(profile, source or "new")
        else:
            self._session.accept_profile(profile, self._session.state.source)
        self._session.notify("Profile", f'now working on {profile.id} "{profile.name}"', color="green")

    def _save(self) -> None:
        profile = self._session.state.profile
        folder = Path(self._session.studio.save_dir)
        path = folder / f"{profile.id}.json"
        existed = path.exists()
        try:
            path.write_text(profile.to_json())
        except OSError as e:
            self._session.notify("Not saved", f"{path}: {e.strerror}", color="red", seconds=10.0)
            return
        self._session.notify("Saved", f"{path}{' (replaced)' if existed else ''}", color="green")

    def refresh(self) -> None:
        """Show the current profile: names, kind, hash, and what this client changed."""
        state = self._session.state
        p = state.profile
        edited = state.edited()
        changes = ", ".join(html.escape(k) for k in list(edited)[:8]) + (" ..." if len(edited) > 8 else "")
        rows = [
            ["name", html.escape(p.name)],
            ["id", f'<span class="sf-profile-id">{html.escape(p.id)}</span>'],
            ["kind", html.escape(p.kind)],
            ["from", html.escape(state.source)],
            ["hash", f'<code class="sf-profile-hash" title="{p.content_hash}">{p.content_hash[:16]}</code>'],
            [
                "edited",
                f'<span class="sf-edited" data-count="{len(edited)}">{len(edited)} value(s)</span>'
                + (f"<br>{changes}" if changes else ""),
            ],
        ]
        self.info.content = table_html("sf-profile", [], rows, title="Current profile")
