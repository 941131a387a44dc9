"""The commands under test, declared once: covering a command is a matter of adding it here.

Each :class:`~robustness.harness.Command` lists its variants (argv templates over the corpus
placeholders, see ``robustness/corpus.py``); every fault whose kind matches one of a variant's
placeholders is run against that variant. A command is exercised only when it is registered in the
CLI of the branch under test (``robustness.harness.available_commands``), so declarations for
commands still being built elsewhere simply wait (their cases skip with that reason).

The argv templates follow the interfaces given in the stage issues (notes/issue*.txt); when a
command lands with different flags, fix its template here.
"""

from __future__ import annotations

from robustness.harness import Command, Variant

REALSENSE = ("directfusion.io.realsense",)  # the RealSense reader (branch io)

COMMANDS: list[Command] = [
    Command(
        "info",
        (
            Variant("capture", ("info", "{capture}")),
            Variant("tum", ("info", "{tum}", "--rig", "{rig}")),
            Variant("rig", ("info", "{rig}")),
            Variant("bag", ("info", "{recording}"), requires=REALSENSE),
            Variant("db3", ("info", "{recording_db3}"), requires=REALSENSE),
        ),
        reads_frames=False,  # info reads indexes and metadata, never pixels
        issue="issue 2 (foundation)",
    ),
    Command(
        "evaluate",
        (Variant("", ("evaluate", "{estimate}", "--gt", "{trajectory}", "--json", "{out_file:json}")),),
        markers=("{out_file}",),
        issue="issue 2 (foundation)",
    ),
    Command(
        "align",
        (
            # -j 1: inline (a spawn pool costs ~2 s per case); the "pool" variant keeps the default pool
            Variant("capture", ("align", "{capture_d415}", "-o", "{out}", "-j", "1")),
            Variant("rig", ("align", "{capture_d415}", "--rig", "{rig_d415}", "-o", "{out}", "-j", "1")),
            Variant("db3", ("align", "{recording_db3}", "-o", "{out}", "-j", "1"), requires=REALSENSE),
            Variant("pool", ("align", "{capture_d415}", "-o", "{out}"), faults=("png-truncated",)),
        ),
        frame_faults="skip-or-error",  # "reported and skipped or a clear error by flag, never a silent hole"
        markers=("{out}/capture.yaml",),
        issue="issue 4",
    ),
    Command(
        "track",
        (
            Variant("", ("track", "{capture}", "-o", "{out}")),
            Variant("tum", ("track", "{tum}", "--rig", "{rig}", "-o", "{out}")),
        ),
        frame_faults="skip-or-error",
        markers=("{out}/trajectory.tum",),
        issue="issue 5",
    ),
    Command(
        "fuse",
        (Variant("", ("fuse", "{capture}", "--trajectory", "{trajectory}", "-o", "{out}")),),
        frame_faults="skip-or-error",
        markers=("{out}/config.yaml",),  # written last
        issue="issue 6",
    ),
    Command(
        "calibrate",
        (Variant("", ("calibrate", "--board", "9x6@0.025", "--camera", "rgb={board}", "-o", "{out_file:yaml}")),),
        markers=("{out_file}",),
        issue="issue 3",
    ),
    Command(
        "target",
        (Variant("", ("target", "9x6@0.025", "-o", "{out_file:svg}")),),
        markers=("{out_file}",),
        issue="issue 3",
    ),
    Command(
        "reconstruct",
        (Variant("", ("reconstruct", "{capture}", "-o", "{out}")),),
        frame_faults="skip-or-error",
        markers=("{out}/trajectory.tum",),  # written last
        issue="issue 7",
    ),
    Command(
        "render",
        (
            Variant("pose", ("render", "{surfel_map}", "--rig", "{rig}", "--pose", "0 0 0 0 0 0 1",
                             "-o", "{out_file:png}")),
            Variant("trajectory", ("render", "{surfel_map}", "--rig", "{rig}", "--trajectory", "{trajectory}",
                                   "--frame", "0", "-o", "{out_file:png}")),
        ),
        reads_frames=False,
        markers=("{out_file}",),
        issue="issue 15",
    ),
    Command(
        "mesh",
        (Variant("", ("mesh", "{surfel_map}", "-o", "{out_file:ply}")),),
        reads_frames=False,
        markers=("{out_file}",),
        issue="issue 15",
    ),
    Command(
        "demo",
        (Variant("", ("demo", "-o", "{out}")),),
        baseline=False,  # a full demo run takes up to 2 minutes; its own tests run it
        issue="issue 2 (foundation)",
    ),
]

BY_NAME = {c.name: c for c in COMMANDS}
