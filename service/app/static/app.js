// The study app's page (service/api/participation.py): one participant's session, stage by stage.
// Every move is checked against the world's transition table before it is taken; the server
// checks each finished episode again. In a world that slips (world.server_steps) the server
// draws where each move lands: the page asks it for every step. No token: the session is an
// HttpOnly cookie.
"use strict";
(function () {
  const base = document.body.dataset.base;
  const $ = (id) => document.getElementById(id);
  const KEYS = { ArrowUp: "Up", ArrowDown: "Down", ArrowLeft: "Left", ArrowRight: "Right", ".": "Stay", s: "Stay" };
  let state = null;
  let episode = null; // {practice, server, number, s, actions, times, last, busy}

  function say(text) { $("status").textContent = text; }

  async function call(path, body) {
    const options = body === undefined ? { credentials: "same-origin" } : {
      method: "POST", credentials: "same-origin", headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    };
    const response = await fetch(base + "/api/" + path, options);
    const data = await response.json().catch(() => ({}));
    if (!response.ok) throw new Error(data.detail || ("the server answered " + response.status));
    return data;
  }

  function show(id) {
    for (const section of document.querySelectorAll("main section")) section.hidden = section.id !== id;
  }

  async function load() {
    try {
      state = await call("state");
    } catch (error) {
      document.body.dataset.stage = "error";
      $("title").textContent = "This study cannot be opened here";
      say(error.message);
      return;
    }
    render();
  }

  function render() {
    const stage = state.stage;
    document.body.dataset.stage = stage;
    document.body.dataset.episodes = String(state.episodes_done);
    $("title").textContent = "Study " + state.study;
    if (stage === "consent") {
      $("consent-text").textContent = state.consent;
      show("consent");
    } else if (stage === "instructions") {
      $("instructions-text").textContent = state.instructions;
      show("instructions");
    } else if (stage === "practice") {
      start(true);
    } else if (stage === "demonstrations") {
      start(false);
    } else if (stage === "comparisons") {
      compare();
    } else if (stage === "completion") {
      completion();
    }
    $("title").focus();
  }

  async function step(path, body) {
    try {
      await call(path, body);
      await load();
    } catch (error) {
      say(error.message);
    }
  }

  function start(practice) {
    const world = state.world;
    const play = state.play; // the server's episode in progress: resumed where it was
    episode = {
      practice, server: world.server_steps, number: play ? play.episode : state.episodes_done + 1,
      s: play ? play.states[play.states.length - 1] : world.start, actions: play ? play.actions.slice() : [],
      times: [], last: performance.now(), busy: false,
    };
    $("play-title").textContent = practice
      ? "Practice (not recorded)"
      : "Episode " + (state.episodes_done + 1) + " of " + state.demonstrations;
    const reward = $("reward");
    reward.replaceChildren();
    for (const term of world.reward.terms) {
      const item = document.createElement("li");
      const shown = term.value !== null ? String(term.value)
        : term.range ? term.range[0] + " to " + term.range[1] : "unknown";
      item.textContent = term.term.replace("_", " ") + (term.letter ? " (" + term.letter + ")" : "") + ": " + shown;
      reward.append(item);
    }
    if (!world.reward.terms.length) {
      const item = document.createElement("li");
      item.textContent = world.reward.observability === "unknown" ? "The rewards are not shown." : "";
      if (item.textContent) reward.append(item);
    }
    const buttons = $("buttons");
    buttons.replaceChildren();
    world.actions.forEach((name, a) => {
      const button = document.createElement("button");
      button.type = "button";
      button.textContent = name;
      button.dataset.action = String(a);
      button.addEventListener("click", () => act(a));
      buttons.append(button);
    });
    show("play");
    draw();
    const over = episode.actions.length >= world.horizon || world.terminal.includes(episode.s);
    if (play && over) finishEpisode(); // the server's episode ended before a reload
  }

  function draw() {
    const world = state.world;
    const s = episode.s;
    const left = world.horizon - episode.actions.length;
    $("steps").textContent = left + (left === 1 ? " step left" : " steps left");
    for (const button of $("buttons").children) {
      button.disabled = episode.busy || world.next[s][Number(button.dataset.action)] < 0;
    }
    const grid = world.grid;
    if (!grid) {
      $("grid").hidden = true;
      $("where").textContent = "You are in state " + s + ".";
      return;
    }
    const here = grid.cells[s];
    const box = $("grid");
    paintGrid(box, grid, s);
    const carrying = grid.in_hand.includes(s) ? ", carrying a coin" : "";
    box.setAttribute("aria-label", "the map; you are at row " + (here[0] + 1) + ", column " + (here[1] + 1) + carrying);
    $("where").textContent = "Row " + (here[0] + 1) + ", column " + (here[1] + 1) + carrying + ".";
  }

  // The map in state s, drawn into box: walls, base, the coins still there, the agent.
  function paintGrid(box, grid, s) {
    const here = grid.cells[s];
    const remaining = grid.remaining[s];
    const coins = new Map();
    grid.coins.forEach((coin, i) => { if (remaining[i]) coins.set(coin.cell[0] + "," + coin.cell[1], coin); });
    box.style.gridTemplateColumns = "repeat(" + grid.cols + ", minmax(0, 4rem))";
    box.replaceChildren();
    for (let r = 0; r < grid.rows; r++) {
      for (let c = 0; c < grid.cols; c++) {
        const cell = document.createElement("div");
        const ch = (grid.map[r] || "")[c] || "#";
        cell.className = "cell";
        if (ch === "#" || ch === " ") cell.classList.add("wall");
        if (ch === "B") { cell.classList.add("base"); cell.textContent = "B"; }
        const coin = coins.get(r + "," + c);
        if (coin) { cell.classList.add("coin"); cell.textContent = coin.letter; }
        if (here[0] === r && here[1] === c) { cell.classList.add("agent"); cell.textContent = "☺"; }
        box.append(cell);
      }
    }
  }

  // --- the comparison stage: two trajectories animated side by side, left / right / equal ---
  const CHOICE_KEYS = { ArrowLeft: "left", ArrowRight: "right", "=": "equal" };
  const STEP_MS = 700;
  let question = null; // {query, of, left, right, shown, t, timer, busy}

  async function compare() {
    let next;
    try {
      next = await call("comparison");
    } catch (error) {
      say(error.message);
      return;
    }
    if (question && question.timer) clearInterval(question.timer);
    question = { ...next, shown: performance.now(), t: 0, timer: null, busy: false };
    document.body.dataset.query = String(next.query);
    $("compare-title").textContent = "Question " + next.query + " of " + next.of;
    for (const side of ["left", "right"]) {
      $("moves-" + side).textContent = "Moves: " + (question[side].actions.join(", ") || "none") + ".";
      $("moves-" + side).dataset.actions = question[side].actions.join(",");
    }
    for (const button of document.querySelectorAll("#choices button")) button.disabled = false;
    show("compare");
    replay();
  }

  function replay() {
    if (!question) return;
    if (question.timer) clearInterval(question.timer);
    question.t = 0;
    paintPair();
    const steps = Math.max(question.left.states.length, question.right.states.length);
    question.timer = setInterval(() => {
      question.t = question.t + 1 >= steps + 2 ? 0 : question.t + 1; // hold the end two beats, then again
      paintPair();
    }, STEP_MS);
  }

  function paintPair() {
    const grid = state.world.grid;
    for (const side of ["left", "right"]) {
      const states = question[side].states;
      const s = states[Math.min(question.t, states.length - 1)];
      const box = $("board-" + side);
      if (grid) {
        paintGrid(box, grid, s);
        const here = grid.cells[s];
        box.setAttribute("aria-label", "the " + side + " map, at row " + (here[0] + 1) + ", column " + (here[1] + 1));
      } else {
        box.textContent = "State " + s;
      }
    }
    const shown = Math.min(question.t, Math.max(question.left.states.length, question.right.states.length) - 1);
    $("compare-step").textContent = "Step " + shown;
  }

  async function choose(choice) {
    if (!question || question.busy) return;
    question.busy = true;
    for (const button of document.querySelectorAll("#choices button")) button.disabled = true;
    const body = { query: question.query, choice, time_ms: Math.max(0, Math.round(performance.now() - question.shown)) };
    try {
      const done = await call("comparisons", body);
      clearInterval(question.timer);
      say("Answer " + body.query + " saved.");
      if (done.stage === "comparisons") { await compare(); } else { question = null; await load(); }
    } catch (error) {
      question.busy = false;
      for (const button of document.querySelectorAll("#choices button")) button.disabled = false;
      say("Answer " + body.query + " was not saved: " + error.message);
    }
  }

  function compareKeys(event) {
    if ($("compare").hidden || !question) return;
    const choice = CHOICE_KEYS[event.key];
    if (choice === undefined) return;
    event.preventDefault();
    choose(choice);
  }

  function act(a) {
    if (!episode || episode.busy) return;
    const world = state.world;
    const target = world.next[episode.s][a];
    if (target < 0) { say(world.actions[a] + " is not possible here."); return; }
    const now = performance.now();
    const ms = Math.max(0, Math.round(now - episode.last));
    episode.last = now;
    if (episode.server) { serverStep(a, ms); return; }
    episode.times.push(ms);
    moved(a, target);
  }

  function moved(a, target) {
    const world = state.world;
    episode.actions.push(world.actions[a]);
    episode.s = target;
    const left = world.horizon - episode.actions.length;
    say(world.actions[a] + ". " + left + (left === 1 ? " step left." : " steps left."));
    if (left <= 0 || world.terminal.includes(target)) { finishEpisode(); } else { draw(); }
  }

  // A world that slips: the server draws where the move lands (the same answer if sent again).
  async function serverStep(a, ms) {
    episode.busy = true;
    draw();
    const body = { episode: episode.number, step: episode.actions.length + 1, action: state.world.actions[a], time_ms: ms };
    try {
      const done = await call("step", body);
      episode.busy = false;
      moved(a, done.state);
    } catch (error) {
      say("That move was not taken: " + error.message);
      try { state = await call("state"); } catch (ignored) { /* keep what the page has */ }
      render(); // back in step with the server's episode
    }
  }

  async function finishEpisode() {
    episode.busy = true;
    draw();
    if (episode.practice) {
      say("Practice over.");
      await step("advance", { done: "practice" });
      return;
    }
    const number = state.episodes_done + 1;
    if (episode.server) { // stored by the server with its last step
      say("Episode " + number + " saved.");
      await load();
      return;
    }
    const body = { episode: number, actions: episode.actions, step_times_ms: episode.times };
    try {
      await call("episodes", body);
      say("Episode " + number + " saved.");
      await load();
    } catch (error) {
      episode.busy = false;
      say("Episode " + number + " was not saved: " + error.message);
      draw();
    }
  }

  async function completion() {
    try {
      const done = await call("finish", {});
      $("code").textContent = done.code;
      const link = $("redirect");
      if (done.url) { link.href = done.url; link.hidden = false; }
      document.body.dataset.stage = "finished";
      show("completion");
    } catch (error) {
      say(error.message);
    }
  }

  document.addEventListener("keydown", (event) => {
    if ($("play").hidden || !episode) return;
    const name = KEYS[event.key];
    if (name === undefined) return;
    const a = state.world.actions.indexOf(name);
    if (a < 0) return;
    event.preventDefault();
    act(a);
  });
  document.addEventListener("keydown", compareKeys);
  for (const button of document.querySelectorAll("#choices button[data-choice]")) {
    button.addEventListener("click", () => choose(button.dataset.choice));
  }
  $("replay").addEventListener("click", replay);
  $("accept").addEventListener("click", () => step("consent", { accept: true }));
  $("instructions-done").addEventListener("click", () => step("advance", { done: "instructions" }));
  load();
})();
