"""The reliability suite (issue 8): bad inputs, data safety and crash-resume across every command.

What it proves, for every (command, fault) pair: a non-zero exit (or, where a command's policy is
to skip bad frames, exit 0 with a warning naming the file), one ``error: ...`` line on stderr naming
the file and the problem, no traceback, no partial output (no ``.tmp-*`` left, every file left
behind complete and valid, no completion marker after a failure, nothing at all written when the
bad input is found on opening) and every input byte-identical afterwards (sha256 before/after).

Layout:

* ``corpus.py``: the pristine good inputs (tiny synthetic captures, a TUM folder, rigs,
  trajectories, a ``.db3``; the real D435 ``.bag`` by ``data_path``) and the faults (:data:`FAULTS`).
* ``commands.py``: the commands under test and how to call them (:data:`COMMANDS`).
* ``harness.py``: runs one case (in-process through ``tests/conftest.py::cli``, in a subprocess
  for representative and crash-prone cases, or inside a private mount namespace for read-only
  folders and full disks) and checks everything above; renders the table.
* ``crash.py``: crash-resume: start a command, SIGKILL it once it shows progress, rerun it, compare
  the output trees with an uninterrupted run.
* ``memory.py``: RSS sampling of a long run, for the ``longrun`` tests (``-m longrun``).
* ``test_corpus.py`` (the matrix), ``test_harness.py`` (the harness catches what it must),
  ``test_fuzz_parsers.py`` (hypothesis on every text parser), ``test_crash_resume.py``,
  ``test_longrun.py``.
* ``bench/robustness_table.py`` regenerates ``bench/robustness_table.md`` from the same cases.

Add a command: append a ``Command(name, (Variant(label, argv), ...), ...)`` to
``commands.COMMANDS``; argv uses the placeholders of ``corpus.PLACEHOLDER_KINDS`` (``{capture}``,
``{rig}``, ``{trajectory}``, ``{out}``, ``{out_file:json}``, ...). Every fault whose kind matches a
placeholder of a variant then runs against it. Say whether it decodes frames (``reads_frames``),
its policy on bad frames (``frame_faults="error"`` or ``"skip-or-error"``), and its completion
markers (files that only a complete run leaves, e.g. ``{out}/capture.yaml``). Commands not
registered in the CLI of the branch are skipped with that reason, so declaring one early is safe.

Add a fault: in ``corpus.py`` write ``def _my_fault(ctx: FaultContext) -> Effect`` that breaks the
case's copy ``ctx.path`` (or repoints ``ctx.values[ctx.target]``) and returns the strings that name
the culprit, then append ``Fault("my-fault", kind, "what", _my_fault, problem=r"regex",
level="open"|"frames"|"write")`` to ``FAULTS``. Raise ``NotApplicable`` when an input cannot be
broken that way. Set ``subprocess=True`` for faults that may crash a C library (recordings) or
that need a clean process; ``Sandbox`` (returned in the ``Effect``) asks for a read-only folder,
a full tmpfs or an injected ENOSPC.

Run: ``.venv/bin/python -m pytest tests/robustness`` (CI runs it with everything else);
``DIRECTFUSION_ROBUST_SUBPROCESS=1`` runs every case in a subprocess; ``-m longrun`` the long runs.
"""
