"""A sweep cell's ``result.json`` as the aggregates read it, for the sweep and aggregate tests."""


def cell_result(task, learner, variant, seed, test, train=None) -> dict:
    train = test if train is None else train
    splits = {"test": {"normalized_return": test}, "train": {"normalized_return": train}}
    return {
        "cell": {"task": task, "learner": learner, "variant": variant, "seed": seed},
        "returns": splits,
    }
