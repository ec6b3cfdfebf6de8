"""The default Rerun layout sent with every recording (see `common.viz` for the paths).

Left: one 2D map of the world with every actor (robots, laser rays, goals, trajectories
coloured by controller, episode-end markers) and, under it, the legend of its colours.
Right, top: switch usage, episode return and success (guided, per actor, beside the policy
alone: the DDPG-alone evaluation), and the evaluation's rates. Right, bottom: one plot per
learner loss and per learner statistic (each on its own scale: the switch loss of ±100 would
flatten a critic loss of 0.1 into a line), replay statistics, depth images. The side panels
start collapsed, so the views get the screen; the time panel starts on `log_time`, the one
clock every service shares, so the curves of all processes line up.

`default_blueprint(curves_tab=..., stats_tab=...)` picks which tab of each group is open
(tests open each in turn); a viewer opens the first ones.
"""

from __future__ import annotations

from sguide.common.viz.lazy import rr, rrb
from sguide.common.viz.world import LEGEND, LEGEND_SPACING

LOSS_KEYS = ("critic_loss", "actor_loss", "switch_loss", "baseline_loss")
LEARNER_KEYS = ("q_mean", "td_abs_mean", "switch_entropy", "updates_per_s", "weight_lag")
EVAL_RATE_KEYS = ("success_rate", "crash_rate", "timeout_rate")
# The tabs of the two groups on the right, in order.
CURVES_TABS = ("Switch usage", "Episode return", "Success", "Evaluation")
STATS_TABS = ("Losses", "Learner", "Replay", "Depth")
# Shares of the screen: map | curves across; map over legend down the left column.
COLUMN_SHARES = (3.0, 2.0)
MAP_LEGEND_SHARES = (14.0, 1.0)


def _share() -> rrb.ScalarAxis:
    return rrb.ScalarAxis(range=(0.0, 1.0))  # shares and rates: always the whole 0..1


def _plot(**kwargs: object) -> rrb.TimeSeriesView:
    # Every plot spans the whole run: a viewer following live data would otherwise scroll a
    # window of the last minute or so past.
    whole_run = rrb.TimeAxis(
        view_range=rr.TimeRange(
            start=rr.TimeRangeBoundary.infinite(), end=rr.TimeRangeBoundary.infinite()
        )
    )
    return rrb.TimeSeriesView(axis_x=whole_run, **kwargs)


def _plots(name: str, keys: tuple[str, ...], prefix: str) -> rrb.Grid:
    """One plot per key, each on its own y scale."""
    views = [_plot(name=k, origin=f"/{prefix}/{k}") for k in keys]
    return rrb.Grid(*views, name=name, grid_columns=2)


def legend_view() -> rrb.Spatial2DView:
    half = LEGEND_SPACING / 2
    width = (len(LEGEND) - 1) * LEGEND_SPACING
    return rrb.Spatial2DView(
        name="Legend",
        origin="/legend",
        titlebar=False,
        # Room below the dots for their labels.
        visual_bounds=rrb.VisualBounds2D(x_range=(-half, width + half), y_range=(-0.3, 0.5)),
    )


def default_blueprint(
    curves_tab: str = CURVES_TABS[0], stats_tab: str = STATS_TABS[0]
) -> rrb.Blueprint:
    if curves_tab not in CURVES_TABS or stats_tab not in STATS_TABS:
        raise ValueError(
            f"blueprint: tabs are {CURVES_TABS} and {STATS_TABS}, got {curves_tab!r}, {stats_tab!r}"
        )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # Origin "/" so that the y-up transform logged on /world applies (2D views draw
                # y down).
                rrb.Spatial2DView(name="Map", origin="/", contents=["+ /world/**"]),
                legend_view(),
                row_shares=list(MAP_LEGEND_SHARES),
            ),
            rrb.Vertical(
                rrb.Tabs(
                    _plot(name="Switch usage", origin="/curves/usage", axis_y=_share()),
                    _plot(
                        name="Episode return",
                        origin="/curves",
                        contents=["+ /curves/episode_return/**", "+ /curves/eval/mean_return"],
                    ),
                    _plot(
                        name="Success",
                        origin="/curves",
                        contents=["+ /curves/success_rate/**", "+ /curves/eval/success_rate"],
                        axis_y=_share(),
                    ),
                    _plot(
                        name="Evaluation",
                        origin="/curves/eval",
                        contents=[f"+ /curves/eval/{k}" for k in EVAL_RATE_KEYS],
                        axis_y=_share(),
                    ),
                    active_tab=CURVES_TABS.index(curves_tab),
                ),
                rrb.Tabs(
                    _plots("Losses", LOSS_KEYS, "learner"),
                    _plots("Learner", LEARNER_KEYS, "learner"),
                    _plot(name="Replay", origin="/replay"),
                    rrb.Spatial2DView(name="Depth", origin="/actors"),
                    active_tab=STATS_TABS.index(stats_tab),  # by index: names find views only
                ),
            ),
            column_shares=list(COLUMN_SHARES),
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="log_time", state="collapsed"),
    )
