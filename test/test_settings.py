"""Settings from outside the code take the kind of their field's default."""

from __future__ import annotations

import pytest

from rf_annotate_core.settings import like_default


def test_values_take_the_kind_of_the_default():
    assert like_default(2, 4.0) == 2.0
    assert isinstance(like_default(2, 4.0), float)
    assert like_default(3.0, 6) == 3
    assert isinstance(like_default(3.0, 6), int)
    assert like_default(False, True) is False
    assert like_default('mcap', 'sqlite3') == 'mcap'
    turned = like_default([0, 1, 0], (0.0, 0.0, 1.0))
    assert turned == (0.0, 1.0, 0.0)
    assert all(isinstance(v, float) for v in turned)
    assert like_default([1, 2], []) == [1, 2]


@pytest.mark.parametrize(('value', 'default'), [
    (True, 1.0), (1, False), (2.5, 3), ('2', 2.0), (2, 'two'), ('abc', (1.0,)),
    (['a', 'b'], (1.0, 2.0)), (None, 1.0), ({'a': 1}, 1.0),
])
def test_a_value_of_another_kind_is_refused(value, default):
    with pytest.raises(TypeError, match='is not a'):
        like_default(value, default)
