"""The reward fit (``trainer.loop.reward``): live preview fits while a round's labels
arrive leave the run exactly as it was without them."""

from tests.trainer.loop.support import _config, _rows


class _Slow:
    """Labels that arrive one by one, the round's model refitted live after each."""

    def __init__(self, config):
        from trainer.loop.sources import TeacherLabels

        self.inner = TeacherLabels(config)
        self.fits: list[tuple[int, float]] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def collect(self, r, segments, n, reward_model, rng, preview=None):
        answers = self.inner.collect(r, segments, n, reward_model, rng)
        for k in range(1, len(answers)):
            fit = preview(answers[:k])
            self.fits.append((k, fit.train_loss))
        return answers


def test_live_fits_while_labels_arrive_leave_the_run_as_it_was(demos_file, tmp_path):
    from trainer.run import Run

    config = _config(demos_file)
    Run(config, tmp_path / "plain", log=lambda _: None).run()
    slow = _Slow(config)
    Run(config, tmp_path / "live", log=lambda _: None, labels=slow).run()
    assert [k for k, _ in slow.fits] == list(range(1, 8)) * 2  # 8 labels a round: 7 live fits each
    assert len({loss for _, loss in slow.fits}) > 1  # each fit saw the labels it was given
    assert _rows(tmp_path / "live" / "metrics.csv") == [
        {**row, "wall_time_s": live["wall_time_s"]}
        for row, live in zip(_rows(tmp_path / "plain" / "metrics.csv"), _rows(tmp_path / "live" / "metrics.csv"))
    ]
    assert _rows(tmp_path / "live" / "labels.csv") == _rows(tmp_path / "plain" / "labels.csv")
