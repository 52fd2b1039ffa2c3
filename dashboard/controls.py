"""One browser's operator controls: built per client, wired to the :class:`~dashboard.app.DashboardApp` actions.

Every browser gets its own name, token (a password field), follow-camera checkbox and the
operator controls, disabled until it takes control. The numeric fields are validated text
inputs (:mod:`dashboard.fields`): each group's Send stays disabled while a field of it is
invalid, and what is sent is what the fields show. With ``confirm_motion`` (the hardware
profile) Flip and Send trajectory open a modal that says what will move, and send only
on Confirm. After each setpoint the feedback line follows the service's verdict on it
(:class:`~dashboard.decisions.Decisions`).
"""

from __future__ import annotations

import dataclasses
import html
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import viser

from dashboard.fields import FieldSet, FieldSpec, Workspace
from dashboard.views import FollowCamera, mask_token_html

if TYPE_CHECKING:
    from dashboard.app import ActionResult, DashboardApp

PRESET_KINDS = ("hold", "square", "lissajous", "flip")
#: Initial texts of the fields (m, s): the flip's boost and delay as docs/decisions.md "Flips" says.
FIELD_DEFAULTS = {"x": "0", "y": "0", "size": "0.5", "period": "20", "at": "1", "height": "0.3"}
VIEWER_MESSAGE = "viewer: enter the operator token to unlock the controls"


@dataclass
class ClientControls:
    """One browser's own GUI elements (operator controls are disabled until it unlocks)."""

    name: viser.GuiTextHandle
    token: viser.GuiTextHandle
    feedback: viser.GuiMarkdownHandle
    camera: FollowCamera
    gated: list[Any] = field(default_factory=list)
    operating: list[Any] = field(default_factory=list)  # what a replay hides (every operator control)
    fieldsets: list[FieldSet] = field(default_factory=list)
    fields: dict[str, Any] = field(default_factory=dict)
    preset: Any = None
    axis: Any = None
    tuning: dict[str, Any] = field(default_factory=dict)
    override: Any = None  # the "override preflight: reason" text of Arm
    pending_seq: int | None = None  # the setpoint whose verdict the feedback line waits for

    def set_enabled(self, enabled: bool) -> None:
        for handle in self.gated:
            handle.disabled = not enabled
        for fs in self.fieldsets:
            fs.enabled = enabled
            fs.refresh()

    def set_visible(self, visible: bool) -> None:
        """Show or hide the operator controls (hidden while the dashboard shows a replay)."""
        for handle in self.operating:
            if handle.visible != visible:
                handle.visible = visible

    def set_target(self, x: float, y: float) -> None:
        """Show a clicked target (m) in the x / y fields; every group using them is checked again."""
        self.fields["x"].value = f"{x:.3f}"
        self.fields["y"].value = f"{y:.3f}"
        for fs in self.fieldsets:
            fs.refresh()


def feedback_text(result: ActionResult) -> str:
    mark = "ok" if result.ok else "refused / failed"
    return f"**{mark}**: {html.escape(result.message)}"


def verdict_feedback(kind: str, text: str) -> str:
    """The feedback line for a setpoint's outcome (:meth:`Decisions.outcome`)."""
    mark = {"accepted": "accepted", "refused": "refused", "waiting": "sent", "unanswered": "no answer"}[kind]
    return f"**{mark}**: {html.escape(text)}"


def build_controls(app: DashboardApp, client: viser.ClientHandle, specs: dict[str, FieldSpec]) -> ClientControls:
    """The controls of ``client`` in the app's operator tab, wired to ``app``; returned for the app to keep."""
    cid = client.client_id
    g = client.gui
    workspace: Workspace = app.workspace
    with app.operator_tab:
        follow = g.add_checkbox("Follow robot", True, order=0.5, hint="the camera target follows the torso")
        name = g.add_text("Your name", f"operator {cid}", order=1.0)
        token = g.add_text("Operator token", "", order=2.0, hint="unlocks the operator controls")
        mask = g.add_html(mask_token_html(token), order=2.05)
        # Enabled last: viser drops a click on a button whose callback is not registered yet.
        unlock = g.add_button("Take control", icon=viser.Icon.LOCK_OPEN, order=3.0, disabled=True)
        release = g.add_button("Release control", icon=viser.Icon.LOCK, order=4.0, disabled=True)
        feedback = g.add_markdown(VIEWER_MESSAGE, order=5.0)
        controls = ClientControls(name=name, token=token, feedback=feedback, camera=FollowCamera(client, follow))
        controls.gated.append(release)
        # Separate buttons, not a button group: Viser 1.1's client ignores a group's later `disabled` updates.
        verbs = {
            verb: g.add_button(verb, icon=icon, order=6.0 + 0.1 * i, disabled=True)
            for i, (verb, icon) in enumerate(
                (("arm", viser.Icon.POWER), ("disarm", viser.Icon.PLAYER_PAUSE), ("reset", viser.Icon.REFRESH))
            )
        }
        override = g.add_text(
            "override preflight: reason",
            "",
            order=6.05,
            disabled=True,
            hint="arm without a passing preflight (hardware): your written reason, recorded with the arming",
        )
        controls.override = override
        controls.gated += [*verbs.values(), override]

        def text_field(key: str) -> viser.GuiTextHandle:
            spec = specs[key]
            handle = g.add_text(spec.label, FIELD_DEFAULTS[key], disabled=True, hint=f"{spec.name}: {spec.bounds}")
            controls.fields[key] = handle
            controls.gated.append(handle)
            return handle

        folders = [g.add_folder(label, order=order) for label, order in (("Target", 7.0), ("Trajectory", 8.0))]
        with folders[0]:
            text_field("x")
            text_field("y")
            send_target = g.add_button("Send target", disabled=True)
            target_note = g.add_markdown("")
            g.add_markdown("or click on the floor (inside the orange workspace box)")
        with folders[1]:
            controls.preset = g.add_dropdown("kind", PRESET_KINDS, initial_value="square", disabled=True)
            text_field("size")
            text_field("period")
            controls.axis = g.add_dropdown("flip axis", ("pitch", "roll"), initial_value="pitch", disabled=True)
            text_field("at")
            text_field("height")
            send_traj = g.add_button("Send trajectory", disabled=True)
            traj_note = g.add_markdown("")
            send_flip = g.add_button("Flip", icon=viser.Icon.ROTATE_360, disabled=True)
            flip_note = g.add_markdown("")
        folders.append(g.add_folder("Recovery (sim)", order=8.5))
        with folders[-1]:
            respawn_specs = {k: dataclasses.replace(specs[k], name=f"respawn {specs[k].name}") for k in ("x", "y")}
            respawn_fields = {
                k: g.add_text(spec.label, "0", disabled=True, hint=f"{spec.name}: {spec.bounds}")
                for k, spec in respawn_specs.items()
            }
            respawn = g.add_button("Respawn", icon=viser.Icon.ARROW_BACK_UP, disabled=True)
            respawn_note = g.add_markdown("")
            g.add_markdown("stands the simulated robot up there (upright, at rest, IDLE); refused on hardware")
        controls.gated += list(respawn_fields.values())
        folders.append(g.add_folder("Notes", order=8.7))
        with folders[-1]:
            note_text = g.add_text("Note", "", disabled=True, hint="recorded in the session (archer log report)")
            add_note = g.add_button("Add note", icon=viser.Icon.NOTE, disabled=True)
            mark = g.add_button("Mark", icon=viser.Icon.BOOKMARK, disabled=True)
        controls.gated += [note_text, add_note, mark]
        folders.append(g.add_folder("MPC tuning", order=9.0, expand_by_default=False))
        with folders[-1]:
            for wname, bound in app.tuning_bounds.items():
                controls.tuning[wname] = g.add_slider(
                    wname, bound.min, bound.max, bound.step, app.tuning_value(wname), disabled=True
                )
            apply = g.add_button("Apply tuning", disabled=True)
    controls.gated += [controls.preset, controls.axis, apply, *controls.tuning.values()]
    controls.operating = [name, token, mask, unlock, release, *verbs.values(), override, *folders]

    def pick(*keys: str) -> dict[str, Any]:
        return {k: controls.fields[k] for k in keys}

    def in_box(values: dict[str, float]) -> list[str]:
        reason = workspace.refusal(values["x"], values["y"])
        return [] if reason is None else [reason]

    def traj_box(values: dict[str, float]) -> list[str]:
        reach = values["size"] if str(controls.preset.value) in ("square", "lissajous") else 0.0
        reason = workspace.refusal(values["x"], values["y"], reach)
        return [] if reason is None else [reason]

    target_set = FieldSet(specs, pick("x", "y"), [send_target], target_note, in_box)
    traj_set = FieldSet(specs, pick("x", "y", "size", "period", "at", "height"), [send_traj], traj_note, traj_box)
    flip_set = FieldSet(specs, pick("x", "y", "at", "height"), [send_flip], flip_note, in_box)
    respawn_set = FieldSet(respawn_specs, respawn_fields, [respawn], respawn_note, in_box)
    controls.fieldsets = [target_set, traj_set, flip_set, respawn_set]
    controls.preset.on_update(lambda _: traj_set.refresh())

    def act(fs: FieldSet, send: Callable[[dict[str, float]], ActionResult]) -> Callable[[Any], None]:
        def on_click(_: Any) -> None:
            values, problems = fs.values()
            if values is None:
                fs.refresh()
                controls.feedback.content = "**not sent**: " + html.escape("; ".join(problems))
                return
            app.show_result(controls, send(values))

        return on_click

    def confirmed(what: Callable[[dict[str, float]], str], fs: FieldSet, send: Callable[..., Any]) -> Any:
        """``send`` after a Confirm in a modal when the dashboard confirms motion (hardware), else at once."""
        direct = act(fs, send)
        if not app.confirm_motion:
            return direct

        def on_click(event: Any) -> None:
            values, _ = fs.values()
            if values is None:
                direct(event)
                return
            with g.add_modal("Confirm motion on the hardware") as modal:
                g.add_markdown(f"**{html.escape(what(values))}** — the robot will move. Send it?")
                ok = g.add_button("Confirm", color="red")
                cancel = g.add_button("Cancel")

            def on_ok(_: Any) -> None:
                modal.close()
                direct(event)

            def on_cancel(_: Any) -> None:
                modal.close()
                controls.feedback.content = "**not sent**: cancelled"

            ok.on_click(on_ok)
            cancel.on_click(on_cancel)

        return on_click

    unlock.on_click(lambda _: app.on_unlock(client, controls, unlock))
    release.on_click(lambda _: app.on_release(client, controls, unlock))
    for verb in ("disarm", "reset"):
        verbs[verb].on_click(_command(app, cid, controls, verb))

    def arm(_: Any) -> None:
        reason = str(override.value).strip()
        result = app.send_command(cid, "arm", override_preflight=reason)
        if result.ok and reason:
            override.value = ""  # type: ignore[misc]  # has a setter; an override is for one arming
        app.show_result(controls, result)

    verbs["arm"].on_click(arm)

    def note(kind: str) -> Callable[[Any], None]:
        def on_click(_: Any) -> None:
            result = app.send_note(cid, kind, str(note_text.value))
            if result.ok:
                note_text.value = ""  # type: ignore[misc]  # has a setter
            app.show_result(controls, result)

        return on_click

    add_note.on_click(note("note"))
    mark.on_click(note("marker"))
    respawn.on_click(act(respawn_set, lambda v: app.send_respawn(cid, (v["x"], v["y"]))))
    send_target.on_click(act(target_set, lambda v: app.send_setpoint(cid, (v["x"], v["y"]))))
    send_traj.on_click(
        confirmed(
            lambda v: (
                f"{controls.preset.value} of size {v['size']:g} m, period {v['period']:g} s "
                f"about ({v['x']:g}, {v['y']:g})"
            ),
            traj_set,
            lambda v: app.send_preset(cid, str(controls.preset.value), str(controls.axis.value), v),
        )
    )
    send_flip.on_click(
        confirmed(
            lambda v: f"{controls.axis.value} flip at ({v['x']:g}, {v['y']:g}) in {v['at']:g} s",
            flip_set,
            lambda v: app.send_flip(
                cid, (v["x"], v["y"]), axis=str(controls.axis.value), at=v["at"], height=v["height"]
            ),
        )
    )
    apply.on_click(
        lambda _: app.show_result(
            controls, app.send_tuning(cid, {n: float(h.value) for n, h in controls.tuning.items()})
        )
    )
    for fs in controls.fieldsets:
        fs.refresh()
    unlock.disabled = False
    return controls


def _command(app: DashboardApp, cid: int, controls: ClientControls, verb: str) -> Callable[[Any], None]:
    def on_click(_: Any) -> None:
        app.show_result(controls, app.send_command(cid, verb))

    return on_click
