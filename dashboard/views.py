"""What each browser sees besides the panels: the follow-robot camera, the masked token field, the workspace box.

Follow camera: each client's camera target moves towards the torso's xy with a first-order
lag of :data:`FOLLOW_TAU_S` (``target += (1 − exp(−dt/τ)) (torso − target)``), and the camera
position moves with it by the same step, so the operator's own orbit (distance, angle) is
kept. A step under :data:`FOLLOW_DEADBAND_M` sends nothing (no websocket traffic while the
robot stands still). A checkbox per client turns it off.

Token field: Viser 1.1's text input has no password mode, so an HTML element of the same
client marks the input labelled by the token handle ``type="password"`` (a
``MutationObserver`` does it again whenever the panel is re-rendered, e.g. after a tab switch).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np
import viser

from dashboard.fields import Workspace

#: Time constant of the follow camera, s.
FOLLOW_TAU_S = 0.4
#: Smallest target move the follow camera sends, m.
FOLLOW_DEADBAND_M = 0.005
WORKSPACE_COLOR = (217, 115, 26)
#: Height of the workspace box's walls drawn, m.
WORKSPACE_HEIGHT_M = 0.3


def follow_step(target_xy: Sequence[float], torso_xy: Sequence[float], dt_s: float) -> tuple[float, float]:
    """The camera target after ``dt_s`` s of the first-order lag towards ``torso_xy`` (world m)."""
    gain = 1.0 - math.exp(-max(0.0, dt_s) / FOLLOW_TAU_S)
    return (
        float(target_xy[0]) + gain * (float(torso_xy[0]) - float(target_xy[0])),
        float(target_xy[1]) + gain * (float(torso_xy[1]) - float(target_xy[1])),
    )


class FollowCamera:
    """One client's follow-robot camera (on by default; ``checkbox`` turns it off)."""

    def __init__(self, client: viser.ClientHandle, checkbox: viser.GuiCheckboxHandle) -> None:
        self.client = client
        self.checkbox = checkbox

    def follow(self, torso_xy: Sequence[float], dt_s: float) -> bool:
        """Move the camera one step towards ``torso_xy``; True if it moved."""
        if not self.checkbox.value:
            return False
        camera = self.client.camera
        look = np.asarray(camera.look_at, dtype=float)
        new_xy = follow_step((float(look[0]), float(look[1])), torso_xy, dt_s)
        step = np.array([new_xy[0] - look[0], new_xy[1] - look[1], 0.0])
        if float(np.hypot(step[0], step[1])) < FOLLOW_DEADBAND_M:
            return False
        position = np.asarray(camera.position, dtype=float) + step
        with self.client.atomic():
            camera.look_at = tuple(look + step)
            camera.position = tuple(position)
        return True


def mask_token_html(token_handle: viser.GuiTextHandle) -> str:
    """HTML that turns the input of ``token_handle`` (by its label's ``for``) into a password field."""
    uuid = json.dumps(token_handle._impl.uuid)  # the label's htmlFor: the only stable hook Viser gives
    script = (
        "(function(){const id=" + uuid + ";"
        "const mask=()=>document.querySelectorAll('label[for=\"'+id+'\"]').forEach(l=>{"
        "const i=l.closest('.mantine-Flex-root')?.querySelector('input');"
        "if(i&&i.type!=='password'){i.type='password';i.autocomplete='off';}});"
        "mask();new MutationObserver(mask).observe(document.body,{childList:true,subtree:true});})()"
    )
    return f'<img alt="" style="display:none" src="data:," onerror="{html_attr(script)}">'


def html_attr(text: str) -> str:
    """``text`` escaped for a double-quoted HTML attribute."""
    return text.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;")


def workspace_segments(workspace: Workspace, height_m: float = WORKSPACE_HEIGHT_M) -> np.ndarray:
    """The workspace box's edges (floor rectangle, top rectangle at ``height_m``, four posts): (12, 2, 3) m."""
    (x0, x1), (y0, y1) = workspace.x, workspace.y
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    segs = []
    for z in (0.0, height_m):
        for i in range(4):
            (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
            segs.append(((ax, ay, z), (bx, by, z)))
    segs += [((cx, cy, 0.0), (cx, cy, height_m)) for cx, cy in corners]
    return np.asarray(segs, dtype=np.float32)


def add_workspace(scene: viser.SceneApi, workspace: Workspace) -> viser.LineSegmentsHandle:
    """Draw the workspace box (setpoints outside it are refused, by the dashboard and the service)."""
    return scene.add_line_segments(
        "/workspace", workspace_segments(workspace), WORKSPACE_COLOR, thickness=2.0, thickness_units="screen"
    )
