"""The one training loop (:mod:`torchrl_a2.training.loop`): schedule, clipping, guarded steps, evaluation,
best weights, early stopping and resume, on a recipe small enough to reason about."""
import pytest
import torch

from torchrl_a2.training.common import ResumableState
from torchrl_a2.training.loop import CosineSchedule, LoopSettings, Recipe, train


class Fit(Recipe):
    """Fits ``y = 2 x`` on a fixed sample; ``evals`` scripts what each evaluation reports."""

    name = "fit"

    def __init__(self, model, evals=None, interrupt_at=None, nan_at=()):
        self.model, self.evals, self.interrupt_at, self.nan_at = model, list(evals or []), interrupt_at, set(nan_at)
        self.generator = torch.Generator().manual_seed(0)
        self.collected, self.closed = [], False

    def collect(self, iteration):
        if iteration == self.interrupt_at:
            raise KeyboardInterrupt
        self.collected.append(iteration)
        return torch.randn(16, 1, generator=self.generator)

    def loss(self, x, iteration, update):
        loss = (self.model(x) - 2 * x).pow(2).mean()
        return loss * float("nan") if iteration in self.nan_at else loss

    def evaluate(self):
        return {"score": self.evals.pop(0) if self.evals else float(self.model.weight.detach())}

    def state_dict(self):
        return {"rng": self.generator.get_state()}

    def load_state_dict(self, payload):
        self.generator.set_state(payload["rng"])

    def close(self):
        self.closed = True


def _model():
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return torch.nn.Linear(1, 1, bias=False)


def _run(recipe, model, settings, **kwargs):
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    return train(recipe, model, optimizer, settings, progress=False, **kwargs)


def test_records_evaluations_and_schedule():
    model = _model()
    optimizer = torch.optim.SGD(model.parameters(), lr=1.0)
    rates = []
    result = train(Fit(model), model, optimizer, LoopSettings(6, updates=2, eval_every=3),
                   schedule=lambda step: rates.append(step) or 0.2, progress=False)
    assert rates == list(range(12))  # one rate per optimizer step, counted across iterations
    assert [r["iteration"] for r in result.history] == [3, 6]
    assert result.summary is result.history[-1] and result.iterations == 6
    assert abs(float(model.weight.detach()) - 2.0) < 0.1


def test_cosine_schedule_ends_at_its_floor():
    s = CosineSchedule(1e-2, 1e-4, total=8)
    assert s(0) == pytest.approx(1e-2) and s(8) == pytest.approx(1e-4) and s(4) == pytest.approx(0.00505)


def test_keeps_the_best_weights_and_stops_after_patience():
    model = _model()
    recipe = Fit(model, evals=[5.0, 1.0, 3.0, 4.0, 0.5])
    result = _run(recipe, model, LoopSettings(10, eval_every=1, best=("score", "min"), patience=2))
    # evaluations 5, 1, 3, 4: two without improving on 1, so the run stops at iteration 4
    assert result.stopped_early and result.iterations == 4 and recipe.collected == [0, 1, 2, 3]
    assert result.best["score"] == 1.0 and result.best["iteration"] == 2
    torch.testing.assert_close(model.state_dict()["weight"], result.best_state["weight"])
    assert recipe.closed


def test_skips_a_step_whose_loss_is_not_finite():
    model = _model()
    before = model.weight.detach().clone()
    _run(Fit(model, nan_at={0}), model, LoopSettings(1, grad_clip=1.0, skip_nonfinite=True))
    torch.testing.assert_close(model.weight.detach(), before)  # the NaN step was skipped
    _run(Fit(model, nan_at={0}), model, LoopSettings(1, grad_clip=1.0))
    assert torch.isnan(model.weight).all()  # without the guard, the NaN reaches the weights


def test_resumes_to_the_same_weights_and_history(tmp_path):
    settings = LoopSettings(8, eval_every=2, checkpoint_every=1, best=("score", "max"))
    straight = _model()
    reference = _run(Fit(straight), straight, settings, state=ResumableState(tmp_path / "a.pt", "fit_state", {}))
    interrupted = _model()
    state = ResumableState(tmp_path / "b.pt", "fit_state", {})
    recipe = Fit(interrupted, interrupt_at=5)
    with pytest.raises(KeyboardInterrupt):
        _run(recipe, interrupted, settings, state=state)
    assert recipe.closed  # released however the loop ends
    resumed = _model()
    recipe = Fit(resumed)
    result = _run(recipe, resumed, settings, state=state)
    assert recipe.collected == [5, 6, 7]
    torch.testing.assert_close(resumed.state_dict(), straight.state_dict())
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in result.history]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in reference.history]


def test_a_finished_early_stopped_run_resumes_as_finished(tmp_path):
    settings = LoopSettings(10, eval_every=1, checkpoint_every=5, best=("score", "min"), patience=1)
    state = ResumableState(tmp_path / "s.pt", "fit_state", {})
    model = _model()
    first = _run(Fit(model, evals=[1.0, 2.0]), model, settings, state=state)
    again = Fit(model)
    second = _run(again, model, settings, state=state)
    assert first.stopped_early and second.stopped_early and again.collected == []
    assert second.best == first.best


def test_refuses_bad_settings():
    with pytest.raises(ValueError, match="iterations"):
        LoopSettings(0)
    with pytest.raises(ValueError, match="updates"):
        LoopSettings(3, updates=True)
    with pytest.raises(ValueError, match="best"):
        LoopSettings(3, best=("score", "lowest"))
    with pytest.raises(ValueError, match="patience"):
        LoopSettings(3, patience=2)
    with pytest.raises(ValueError, match="eval_every"):
        LoopSettings(3, best=("score", "min"))


def test_the_guard_reads_the_gradient_without_clipping_and_the_record_counts_skips():
    model = _model()
    before = model.weight.detach().clone()
    result = _run(Fit(model, evals=[1.0], nan_at={0}), model, LoopSettings(1, skip_nonfinite=True, eval_every=1))
    torch.testing.assert_close(model.weight.detach(), before)
    assert result.summary["skipped_steps"] == 1


def test_an_evaluated_iteration_is_logged_whatever_log_every_says(tmp_path):
    from torchrl.record.loggers import CSVLogger

    model = _model()
    logger = CSVLogger(exp_name="fit", log_dir=str(tmp_path))
    _run(Fit(model), model, LoopSettings(5, eval_every=3, log_every=2), logger=logger)
    scores = (tmp_path / "fit" / "scalars" / "fit" / "score.csv").read_text().split()
    assert [int(line.split(",")[0]) for line in scores] == [3, 5]  # iteration 3 evaluated, 5 the last


def test_a_nan_evaluation_is_never_the_best():
    model = _model()
    result = _run(Fit(model, evals=[float("nan"), 2.0]), model, LoopSettings(2, eval_every=1, best=("score", "min")))
    assert result.best["score"] == 2.0


def test_a_recipe_state_may_not_take_the_loops_keys(tmp_path):
    class Clash(Fit):
        def state_dict(self):
            return {"history": []}

    model = _model()
    with pytest.raises(ValueError, match="history"):
        _run(Clash(model), model, LoopSettings(1, checkpoint_every=1),
             state=ResumableState(tmp_path / "s.pt", "fit_state", {}))


def test_the_recipe_is_closed_when_its_state_is_refused(tmp_path):
    model = _model()
    _run(Fit(model), model, LoopSettings(1, checkpoint_every=1), state=ResumableState(tmp_path / "s.pt", "fit_state",
                                                                                      {"lr": 1}))
    recipe = Fit(model)
    with pytest.raises(Exception, match="config"):
        _run(recipe, model, LoopSettings(1, checkpoint_every=1), state=ResumableState(tmp_path / "s.pt", "fit_state",
                                                                                       {"lr": 2}))
    assert recipe.closed
