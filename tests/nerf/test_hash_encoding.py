"""The hash-grid encoding: trilinear interpolation and the spatial hash by hand, and its gradient."""

import torch

from lens_core.nerf.encoding import HashGridEncoding, _GatherRows


def test_dense_level_interpolates_trilinearly():
    # One level of resolution 4 over [0, 1]^3: 5^3 = 125 vertices fit the table, so indexing is dense,
    # index = x + 5 y + 25 z. Storing f = x + 10 y + 100 z at vertex (x, y, z) (a linear function),
    # trilinear interpolation reproduces it: at p = (0.3, 0.55, 0.9), vertex units are 4 p = (1.2, 2.2, 3.6),
    # so f = 1.2 + 22 + 360 = 383.2.
    encoding = HashGridEncoding((0, 0, 0, 1, 1, 1), levels=1, features=1, log2_table=20, base_resolution=4,
                                max_resolution=4)
    vertex = torch.arange(125)
    x, y, z = vertex % 5, (vertex // 5) % 5, vertex // 25
    with torch.no_grad():
        encoding.table[:, 0] = (x + 10 * y + 100 * z).float()
    torch.testing.assert_close(encoding(torch.tensor([[0.3, 0.55, 0.9]])), torch.tensor([[383.2]]))


def test_hashed_level_uses_the_instant_ngp_hash():
    # Resolution 64 needs 65^3 vertices > 2^10 entries, so the level hashes:
    # h = (x * 1 XOR y * 2654435761 XOR z * 805459861) mod 2^10, computed here with Python integers.
    encoding = HashGridEncoding((0, 0, 0, 1, 1, 1), levels=1, features=1, log2_table=10, base_resolution=64,
                                max_resolution=64)
    assert not bool(encoding.dense[0])
    cell = torch.tensor([[[[7, 8], [30, 31], [63, 64]]]], dtype=torch.int32)  # (N=1, L=1, axis, corner)
    index = encoding._corner_index(cell)[0, 0]  # (2, 2, 2)
    for i, xv in enumerate((7, 8)):
        for j, yv in enumerate((30, 31)):
            for k, zv in enumerate((63, 64)):
                expected = ((xv * 1) ^ (yv * 2654435761) ^ (zv * 805459861)) % 2**10
                assert int(index[i, j, k]) == expected


def test_gather_rows_gradient_matches_indexing():
    # _GatherRows is table[index] with an index_add_ backward; repeated rows must accumulate.
    table = torch.randn(6, 2, requires_grad=True)
    index = torch.tensor([0, 3, 3, 5, 0, 0])
    upstream = torch.randn(6, 2)
    (_GatherRows.apply(table, index) * upstream).sum().backward()
    fast = table.grad.clone()
    table.grad = None
    (table[index] * upstream).sum().backward()
    torch.testing.assert_close(fast, table.grad)
    assert torch.equal(_GatherRows.apply(table, index), table[index])


def test_encoding_gradient_reaches_only_touched_entries():
    torch.manual_seed(0)
    encoding = HashGridEncoding((-1, -1, -1, 1, 1, 1), levels=2, features=2, log2_table=12, base_resolution=2,
                                max_resolution=4)
    # Level sizes 3^3 = 27 and 5^3 = 125 (both dense). One point touches 8 vertices per level.
    assert encoding.table.shape == (27 + 125, 2)
    encoding(torch.tensor([[0.1, -0.3, 0.7]])).sum().backward()
    touched = (encoding.table.grad.abs().sum(dim=1) > 0).sum()
    assert int(touched) <= 16
    # Trilinear weights of one level sum to 1, so each feature's gradient sums to 1 per level.
    torch.testing.assert_close(encoding.table.grad.sum(dim=0), torch.tensor([2.0, 2.0]))
