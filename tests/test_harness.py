"""The test harness's own rules (conftest): a test's domain starts free of dead processes' Fast DDS
shared-memory ports, and only its own domain's are touched."""
from __future__ import annotations

import conftest


def test_stale_shm_ports_of_the_reserved_domain_are_removed_and_no_others(tmp_path, monkeypatch):
    monkeypatch.setattr(conftest, "SHM_DIR", tmp_path)
    d = 152  # ports 45400..45649
    mine = ["fastrtps_port45411", "fastrtps_port45413_el", "sem.fastrtps_port45415_mutex",
            "fastrtps_port45400", "fastrtps_port45649"]
    others = ["fastrtps_port45399", "fastrtps_port45650", "sem.fastrtps_port45661_mutex",
              "fastrtps_port7000", "fastrtps_0b64541ddae0ae43", "fastrtps_0b64541ddae0ae43_el",
              "fastrtps_port45411.bak", "other_port45411"]
    for name in mine + others:
        (tmp_path / name).write_bytes(b"")
    removed = conftest.clear_stale_shm_ports(d)
    assert sorted(removed) == sorted(mine)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(others)
    assert conftest.clear_stale_shm_ports(d) == []
