"""The operator's gold page (app/gold_page.py) in headless Chromium: an admin marks a pair gold
by its buttons, changes its answer, makes it ordinary again; a labeller is turned away."""

from __future__ import annotations

import httpx

from tests.browser.conftest import seed


def gold_of(server, admin: dict, experiment_id: int) -> dict[int, dict | None]:
    with httpx.Client(base_url=server.url, headers=admin, timeout=30) as c:
        data = c.get(f"/api/v1/experiments/{experiment_id}/comparisons").raise_for_status().json()["data"]
    return {d["id"]: d["gold"] for d in data}


def test_an_admin_marks_a_pair_gold_on_the_gold_page(sqlite_live_server, clip_files, page, artifacts):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1), (2, 3)])
    first, second = s.comparison_ids
    admin_token = s.admin["Authorization"].split()[1]
    page.goto(f"{server.url}/t/{admin_token}")
    page.goto(f"{server.url}/experiments/{s.experiment_id}/dashboard?refresh=0")
    page.click("#gold-link")
    assert page.locator(".gold-pair").count() == 2
    assert page.locator("#gold-counts").inner_text().startswith("0 gold pairs · 2 other pairs")
    # Both clips of a pair load (the operator judges by them).
    page.wait_for_function("[...document.querySelectorAll('#pair-%d video')].every(v => v.readyState >= 1)" % first)

    pair = page.locator(f"#pair-{first}")
    pair.get_by_role("button", name="B is better").click()
    page.wait_for_url(f"**/gold?offset=0&done={first}#pair-{first}")
    assert page.locator("#gold-done").inner_text() == f"Pair {first} saved."
    clip_b = s.clip_ids[1]
    assert gold_of(server, s.admin, s.experiment_id) == {first: {"better_clip_id": clip_b, "equal": False}, second: None}
    marked = page.locator(f"#pair-{first}")
    assert marked.get_attribute("data-gold") == "clip_b" and "gold: B is better" in marked.inner_text()
    assert page.locator(".gold-pair").first.get_attribute("data-comparison") == str(first)  # gold pairs first
    page.screenshot(path=str(artifacts / "gold-page.png"), full_page=True)

    page.locator(f"#pair-{first}").get_by_role("button", name="Equal").click()
    page.wait_for_url(f"**done={first}#pair-{first}")
    assert gold_of(server, s.admin, s.experiment_id)[first] == {"better_clip_id": None, "equal": True}
    page.locator(f"#pair-{first}").get_by_role("button", name="Not gold").click()
    page.wait_for_url(f"**done={first}#pair-{first}")
    assert gold_of(server, s.admin, s.experiment_id) == {first: None, second: None}
    assert page.locator(f"#pair-{first}").get_by_role("button", name="Not gold").count() == 0
    assert page.js_errors == []  # type: ignore[attr-defined]


def test_the_gold_page_refuses_labellers_and_forms_without_the_token(sqlite_live_server, clip_files, page):
    server = sqlite_live_server
    s = seed(server, clip_files, [(0, 1)])
    page.goto(f"{server.url}/t/{s.token}")  # a labeller
    r = page.goto(f"{server.url}/experiments/{s.experiment_id}/gold")
    assert r is not None and r.status == 403 and "Operators only" in page.content()
    with httpx.Client(base_url=server.url, timeout=30) as browser:  # an admin's session, a forged form
        browser.get(f"/t/{s.admin['Authorization'].split()[1]}", follow_redirects=False)
        body = {"comparison_id": s.comparison_ids[0], "answer": "clip_a", "csrf": "forged"}
        assert browser.post(f"/experiments/{s.experiment_id}/gold", data=body).status_code == 403
        body["csrf"] = browser.get(f"/experiments/{s.experiment_id}/gold").text.split('name="csrf" value="')[1].split('"')[0]
        assert browser.post(f"/experiments/{s.experiment_id}/gold", data={**body, "comparison_id": 999999}).status_code == 404
        assert browser.post(f"/experiments/{s.experiment_id}/gold", data={**body, "answer": "left"}).status_code == 422
        assert browser.get("/experiments/999999/gold").status_code == 404
    assert gold_of(server, s.admin, s.experiment_id) == {s.comparison_ids[0]: None}
