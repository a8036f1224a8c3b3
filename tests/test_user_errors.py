"""What a careless operator does, each a clear error (one line, exit 2, no traceback) and
no harm done: files kept, nothing huge left behind."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _python(code: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        **kw,  # type: ignore[arg-type]
    )


def test_a_telemetry_ring_that_cannot_be_allocated_is_an_error() -> None:
    """The ring cannot get its memory (here: a file-size limit; a memory cgroup's limit
    would do the same): a TelemetryError naming the size. Sparse and unbacked, the
    loop's first write past the memory there would kill the service with SIGBUS
    mid-scan."""
    out = _python(
        """
        import resource, signal
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))
        from meshimp.bridge import telemetry
        try:
            telemetry.TelemetryRing(1 << 20)
        except telemetry.TelemetryError as exc:
            print("refused:", exc)
        """
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout == (
        "refused: telemetry_queue 1048576: its ring needs 361 MB of shared memory, which "
        "cannot be had (File too large: this process's file-size limit, ulimit -f); a "
        "smaller telemetry_queue\n"
    ), out.stdout


def test_a_telemetry_ring_that_fits_is_backed_by_memory() -> None:
    from meshimp.bridge import telemetry

    ring = telemetry.TelemetryRing(1000)
    try:
        st = os.fstat(ring._fd)
        assert st.st_size == 8 * (2 + 1000 * telemetry.WIDTH)
        assert st.st_blocks * 512 >= st.st_size  # allocated, not sparse
    finally:
        ring.close()


def _meshimp(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "meshimp", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def _one_clear_line(out: subprocess.CompletedProcess[str], *words: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    for w in words:
        assert w in lines[0], lines[0]


def test_run_keeps_an_existing_telemetry_file_when_the_config_is_refused(tmp_path: Path) -> None:
    kept = tmp_path / "yesterday.jsonl"
    kept.write_text('{"t": 0.0}\n')
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: {model: nowhere.xml}\nsurface: {mesh: nowhere.obj}\nbogus: 1\n")
    out = _meshimp("run", "--config", str(bad), "--telemetry", str(kept))
    assert out.returncode == 2, out.stderr
    assert kept.read_text() == '{"t": 0.0}\n'


def test_run_refuses_a_telemetry_path_it_cannot_write_before_loading(tmp_path: Path) -> None:
    out = _meshimp("run", "--config", "nope.yaml", "--telemetry", str(tmp_path / "no" / "t.jsonl"))
    _one_clear_line(out, "--telemetry", str(tmp_path / "no"))
    (tmp_path / "adir").mkdir()
    out = _meshimp("run", "--config", "nope.yaml", "--telemetry", str(tmp_path / "adir"))
    _one_clear_line(out, "--telemetry", "a directory")


def test_meshes_too_small_for_the_curvature_fit_are_a_mesh_error() -> None:
    """A triangle, a square of two, a fan of four (no vertex with 5 neighbours): a
    MeshError naming it, not numpy's ValueError from deep in the curvature fill."""
    import numpy as np
    import pytest

    from meshimp.geometry import MeshError, SurfaceModel

    tri = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    square = (
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]),
        np.array([[0, 1, 2], [1, 3, 2]]),
    )
    a = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    fan_v = np.vstack([[0, 0, 0.0], np.column_stack([np.cos(a), np.sin(a), 0.1 * np.cos(2 * a)])])
    fan = (fan_v, np.array([[0, 1 + i, 1 + (i + 1) % 4] for i in range(4)]))
    for V, F in (tri, square, fan):
        with pytest.raises(MeshError, match="too small for a surface model"):
            SurfaceModel.from_arrays(V, F, parametrize=False)


def test_mesh_inspect_of_one_triangle_is_one_line_exit_2(tmp_path: Path) -> None:
    tri = tmp_path / "tri.obj"
    tri.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    _one_clear_line(_meshimp("mesh", "inspect", str(tri)), str(tri), "too small")


def test_binary_yaml_is_one_line_exit_2(tmp_path: Path) -> None:
    junk = tmp_path / "junk.yaml"
    junk.write_bytes(bytes(range(256)) * 4)
    _one_clear_line(_meshimp("config", "check", str(junk)), str(junk), "not valid YAML")


def test_busload_rate_nan_or_inf_is_one_line_exit_2() -> None:
    for bad in ("nan", "inf", "-inf"):
        out = _meshimp("busload", "--rate", bad)
        assert out.returncode == 2 and "--rate" in out.stderr and "Traceback" not in out.stderr, (
            bad,
            out.stdout,
            out.stderr,
        )


def test_a_udp_key_longer_than_blake2b_takes_is_a_clear_error(tmp_path: Path) -> None:
    import pytest

    from meshimp.bridge.transport import TransportError
    from meshimp.bridge.udp import UdpTransport

    long_key = tmp_path / "long.key"
    long_key.write_text("k" * 65)
    long_key.chmod(0o600)
    with pytest.raises(TransportError, match="65 bytes, BLAKE2b takes at most 64"):
        UdpTransport(("127.0.0.1", 0), ("127.0.0.1", 9), long_key)


def test_a_distance_set_point_the_margin_would_clamp_is_one_line_from_check_and_run(
    tmp_path: Path, udp_key: Path
) -> None:
    """III-B3 (d_d = -10 mm) with control.d_margin 12 mm on the phantom's d_max of
    12.25 mm: the clamp would command -0.25 mm. Only the mesh knows d_max: ``config
    check`` (which builds the controller) and ``run`` refuse it in one line, the mode,
    the field, the value and the range named, before any link is opened."""
    import yaml

    from tests.test_dmax import seed_iii_a

    data = seed_iii_a(d0=-0.010, d_amplitude=0.0)
    data["control"]["d_margin"] = 0.012
    data["bus"] = {"transport": "udp", "key_file": str(udp_key)}  # (run checks its
    # link before the build: inproc is none)
    config = tmp_path / "b3.yaml"
    config.write_text(yaml.safe_dump(data))
    words = ("control.modes.autonomous.trajectory.d0", "-0.01 m", "[-0.000246512, 0.000246512] m")
    _one_clear_line(_meshimp("config", "check", str(config)), *words)
    run = subprocess.run(  # (without the check, run would wait for an arm: the timeout)
        [sys.executable, "-m", "meshimp", "run", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    _one_clear_line(run, *words)


def test_an_output_directory_in_the_kernels_trees_is_one_line_before_anything_runs() -> None:
    """As root every directory passes os.access: /proc and /sys then failed on the
    first file written, in a traceback (and /dev would have taken the results among the
    devices). ``experiment`` and ``demo`` share the --out check."""
    for out in ("/proc", "/sys/kernel"):
        run = _meshimp("experiment", "III-B3", "--out", out, "--seconds", "3.5")
        _one_clear_line(run, "meshimp experiment: error: --out", out, "the kernel's")
    _one_clear_line(_meshimp("demo", "--out", "/proc"), "meshimp demo: error: --out /proc")


def _outputs(dev: str) -> list[tuple[list[str], str]]:
    """Every command line that writes a file or directory the user names (command, the
    option), the output under a kernel tree; nothing else of the command can run (no
    config, no service, no points)."""
    return [
        (["run", "--config", "nope.yaml", "--telemetry", f"/proc/{dev}.jsonl"], "--telemetry"),
        (["run", "--config", "nope.yaml", "--telemetry", f"/dev/{dev}.rrd"], "--telemetry"),
        (["sim", "--config", "nope.yaml", "--truth", f"/dev/{dev}.json"], "--truth"),
        (["sim", "--config", "nope.yaml", "--truth", f"/sys/{dev}.json"], "--truth"),
        (["soak", "--cycles", "10", "--out", f"/proc/{dev}"], "--out"),
        (["ctl", "--socket", f"/tmp/{dev}.sock", "touch", "--out", f"/dev/{dev}.csv"], "--out"),
        (["config", "schema", "--out", f"/dev/{dev}.json"], "--out"),
        (["mesh", "prepare", "--out", f"/dev/{dev}.stl"], "--out"),
        (
            [
                *("register", "--points", f"/tmp/{dev}.csv", "--init", *"000000"),
                *("--write-config", f"/dev/{dev}.yaml"),
            ],
            "--write-config",
        ),
        (["demo", "--out", f"/dev/{dev}"], "--out"),
    ]


# and experiment, which shares the check of demo's --out
_OUTPUTS = [*_outputs("x"), (["experiment", "III-B3", "--seconds", "3.5", "--out", "x"], "--out")]


@pytest.mark.parametrize("case", range(len(_OUTPUTS)))
def test_every_output_in_a_directory_another_user_can_write_is_refused_before_the_run(
    tmp_path: Path, case: int
) -> None:
    """There another user can swap the entries (world-writable, not sticky), which the
    one writer (io.create) refuses; the check before the run knew only the kernel's
    protected_symlinks rule, so demo, soak and experiment ran and failed at their first
    write (experiment with a traceback). Refused at once in one line naming the
    directory, nothing made."""
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)  # (after mkdir: the umask would clear the world's bits)
    argv, option = _OUTPUTS[case]
    at = argv.index(option) + 1
    argv = [*argv[:at], str(shared / Path(argv[at]).name), *argv[at + 1 :]]
    _one_clear_line(_meshimp(*argv), option, f"{shared} ", "every user")
    assert list(shared.iterdir()) == []


@pytest.mark.parametrize("case", range(len(_outputs("x"))))
def test_every_output_path_in_the_kernels_trees_is_one_line_and_nothing_made(case: int) -> None:
    """As root os.access passes in /proc, /sys and /dev: a telemetry file or ground
    truth there failed deep in the run (a log line, the run went on without its
    record), and in /dev a file was made among the devices. Every output option is
    refused in one line, exit 2, before anything starts, nothing made."""
    dev = f"meshimp-test-{os.getpid()}-{case}"
    argv, option = _outputs(dev)[case]
    path = Path(argv[argv.index(option) + 1])
    try:
        out = _meshimp(*argv)
        made = path.exists()
    finally:
        if path.is_relative_to("/dev") and path.is_dir():  # (made by the code before)
            path.rmdir()
        elif path.is_relative_to("/dev") and path.exists():
            path.unlink()
    _one_clear_line(out, f"meshimp {argv[0]}", f"{option} {path}", "the kernel's")
    assert not made


_FILE_OUTPUTS = [(a, o) for a, o in _outputs("x") if a[0] not in ("soak", "demo")]


@pytest.mark.parametrize("kind", ["fifo", "long"])
@pytest.mark.parametrize("case", range(len(_FILE_OUTPUTS)))
def test_a_fifo_or_a_too_long_name_as_an_output_file_is_one_line(
    tmp_path: Path, case: int, kind: str
) -> None:
    """A FIFO where a file is written blocked the command in its open for ever (no
    reader), and a name longer than the file system takes was os.stat's traceback."""
    argv, option = _FILE_OUTPUTS[case]
    argv = list(argv)
    i = argv.index(option) + 1
    if kind == "fifo":
        path = tmp_path / "out.fifo"
        os.mkfifo(path)
        why = "not a regular file"
    else:
        path = tmp_path / ("a" * 300)
        why = "File name too long"
    argv[i] = str(path)
    out = _meshimp(*argv)
    _one_clear_line(out, f"meshimp {argv[0]}", f"{option} {path}", why)
