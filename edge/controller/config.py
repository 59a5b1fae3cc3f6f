"""The controller's config sections: ``[cycle]`` (one bag's sequence), ``[metrics]``, ``[journal]``
and ``[sim]`` (the simulated station: conveyor, operator, PLC outages)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from edge.config_base import Section, unit


class CycleSection(Section):
    """How one bag is sequenced."""

    conveyor_stop_timeout_s: float = Field(
        10.0,
        gt=0,
        le=300,
        json_schema_extra=unit("s"),
        description="Wait this long after an arrival for the PLC to confirm the conveyor stopped",
    )
    capture_average: int = Field(1, ge=1, le=30, description="Depth frames averaged (median) per view")
    camera_timeout_s: float = Field(2.0, gt=0, le=30, json_schema_extra=unit("s"), description="Per grab")
    capture_retries: int = Field(1, ge=0, le=5, description="Re-grabs of a view after a timeout or bad frame")
    measure_worker: Literal["process", "thread"] = Field(
        "process", description="Where the measurement runs: a worker process (default) or a thread"
    )
    worker_threads: int | None = Field(
        None,
        ge=1,
        le=64,
        description="OpenMP/BLAS threads of the worker process (default: the cores less one, at least 1)",
    )
    worker_nice: int = Field(
        10, ge=0, le=19, description="How much lower than the station the worker process runs (nice)"
    )
    worker_policy: Literal["idle", "nice"] = Field(
        "nice",
        description=(
            "How the worker process yields to the station: nice (worker_nice alone; a wakeup of the "
            "loop can wait a few ms for the worker's time slice) or idle (Linux SCHED_IDLE besides: "
            "it runs on CPU nothing else wants and a waking event loop takes the CPU at once, but a "
            "busy CPU starves it, and a bag then fails at measure_timeout_s)"
        ),
    )
    measure_timeout_s: float = Field(
        60.0, gt=0, le=600, json_schema_extra=unit("s"), description="A measurement longer than this fails"
    )
    arrival_debounce_s: float = Field(
        0.5,
        ge=0,
        le=60,
        json_schema_extra=unit("s"),
        description=(
            "One bag at a time: an arrival while a bag is held, or this soon after the last one "
            "taken, is refused and counted (arrivals_refused)"
        ),
    )
    status_period_s: float = Field(
        0.1, gt=0, le=5, json_schema_extra=unit("s"), description="How often status is refreshed on the buses"
    )
    loop_stall_ms: float = Field(
        20.0,
        ge=0,
        le=60000,
        json_schema_extra=unit("ms"),
        description="A wakeup of the event loop later than this is a stall: logged and counted (0: off)",
    )
    keep_captures: int = Field(
        0, ge=0, le=100000, description="Keep the last N bags' captures in state_dir/captures (0: none)"
    )
    keep_rejected_captures: int = Field(
        20,
        ge=0,
        le=100000,
        description=(
            "Keep the captures of the last N bags not measured ok (rejected, or failed after the views "
            "were taken) in state_dir/captures-rejected, to replay with `edge measure` (0: none)"
        ),
    )

    pictures: bool = Field(
        True,
        description=(
            "Keep each bag's snapshot PNG (its views in false colour and the result) in "
            "state_dir/pictures, within pictures_max_mb and the rotation; best effort: a picture that "
            "cannot be kept is logged and the bag goes on"
        ),
    )
    pictures_max_mb: float = Field(
        100.0,
        gt=0,
        le=1_000_000,
        json_schema_extra=unit("MB"),
        description="The pictures' size cap: the oldest go first beyond it, whatever the rotation",
    )
    pictures_rotation: Literal["count", "age"] = Field(
        "count",
        description="Which pictures go besides the cap: count (all but the last pictures_keep_last) or age "
        "(those older than pictures_max_age_days)",
    )
    pictures_keep_last: int = Field(
        1000, ge=1, le=10_000_000, description="count rotation: keep the last N bags' pictures"
    )
    pictures_max_age_days: float = Field(
        14.0, gt=0, le=3650, json_schema_extra=unit("d"), description="age rotation: keep pictures this long"
    )
    pictures_min_free_mb: float = Field(
        1024.0,
        ge=0,
        le=1_000_000,
        json_schema_extra=unit("MB"),
        description="No picture or kept capture is written that would leave the state directory's file "
        "system less free than this (nor than [journal] min_free_mb): a nearly full SD card keeps its "
        "room for the journal",
    )
    depth_previews: bool = Field(
        True,
        description="Each kept capture's 16-bit depth PNG gets a viewable false-colour companion "
        "(depth_0_colour.png beside depth_0.png)",
    )


class MetricsSection(Section):
    """The Prometheus endpoint (`edge.controller.metrics`): off by default, and on localhost when on."""

    enabled: bool = Field(False, description="Serve /metrics over HTTP (imports prometheus-client)")
    bind_host: str = Field(
        "127.0.0.1", min_length=1, description="Address to listen on (0.0.0.0: every interface)"
    )
    port: int = Field(9108, ge=0, le=65535, description="TCP port of /metrics (0: any free one)")
    update_s: float = Field(
        1.0, gt=0, le=60, json_schema_extra=unit("s"), description="How often the figures are refreshed"
    )


class JournalSection(Section):
    """The result journal (SQLite in the state directory)."""

    file: str = Field("journal.sqlite3", min_length=1, description="File name under station.state_dir")
    min_free_mb: float = Field(
        64.0,
        ge=0,
        le=1_000_000,
        json_schema_extra=unit("MB"),
        description="The journal's floor: with less free on the state directory's file system the station "
        "takes no bag (fault 301, at start and before each bag) until there is room again and a Clear; "
        "kept captures and pictures stop before it (0: off)",
    )


class SimStationSection(Section):
    """The simulated station (`edge run --sim`): conveyor, operator and PLC behaviour."""

    transport_s: float = Field(
        2.0, ge=0, le=120, json_schema_extra=unit("s"), description="Conveyor run time to bring the next bag"
    )
    maintenance_gap_s: float = Field(
        30.0,
        ge=0,
        le=600,
        json_schema_extra=unit("s"),
        description="Out of Production the line runs on: belt rest between bags passing unmeasured",
    )
    cut_fraction: float = Field(0.1, ge=0, le=1, description="Share of bags placed partly out of view")
    max_angle_error_deg: float = Field(
        1.5, ge=0, le=5, json_schema_extra=unit("deg"), description="The rig's unknown angle error, at most"
    )
    operator_delay_s: float = Field(
        3.0,
        ge=0,
        le=600,
        json_schema_extra=unit("s"),
        description="How long the simulated operator takes to release an e-stop or react to a fault",
    )
    plc_outage_s: float = Field(
        4.0, gt=0, le=600, json_schema_extra=unit("s"), description="Length of a plc-disconnect fault"
    )
    plc_poll_s: float = Field(0.1, gt=0, le=5, json_schema_extra=unit("s"), description="Simulated PLC scan")
    render: Literal["process", "thread"] = Field(
        "process",
        description="Where the simulated camera ray-casts: a process of its own or a thread of the station",
    )
    camera_outage_s: float = Field(
        6.0,
        gt=0,
        le=600,
        json_schema_extra=unit("s"),
        description="How long the camera delivers nothing in a camera-timeout fault",
    )
