// The clip-pair player of the labelling panel (an anywidget ES module).
//
// Python (prefrl_nb/ui/clip_pair.py, class ClipPair) owns the data: the synced trait `pairs`
// lists the open pairs, current first, each with its two MP4 clips as binary buffers.
// This view shows the first pair not answered here yet and keeps the second one loaded
// in a hidden set of <video> elements, so after an answer the next pair is on screen at
// once while Python records the answer (a custom message carrying the query id and the
// response time measured here).

const SPEEDS = [0.25, 0.5, 1, 1.5, 2];

const BUTTONS = [
  // [label, css class, text, key hint]
  ["left", "prefrl-left", "Left is better", "←"],
  ["equal", "prefrl-equal", "Equal", "↓"],
  ["cant_tell", "prefrl-cant-tell", "Can't tell", "↑"],
  ["right", "prefrl-right", "Right is better", "→"],
];

function h(tag, className, text) {
  const node = document.createElement(tag);
  if (className) node.className = className;
  if (text !== undefined) node.textContent = text;
  return node;
}

function keyName(event) {
  // " " is the space bar; single letters are matched case-insensitively.
  return event.key.length === 1 ? event.key.toLowerCase() : event.key;
}

function isTypingTarget(target) {
  if (!target || !target.tagName) return false;
  const tag = target.tagName.toUpperCase();
  return tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || target.isContentEditable;
}

function makeVideo(side) {
  const video = h("video", `prefrl-video prefrl-video-${side}`);
  video.muted = true; // muted videos may autoplay in every browser
  video.playsInline = true;
  video.loop = true;
  video.preload = "auto";
  video.disablePictureInPicture = true;
  return video;
}

function render({ model, el }) {
  try {
    return renderPlayer({ model, el });
  } catch (err) {
    el.textContent =
      "The labelling panel's player could not start in this browser: " +
      String(err && err.message ? err.message : err);
    el.classList.add("prefrl-broken");
    return undefined;
  }
}

function renderPlayer({ model, el }) {
  // ---------------------------------------------------------------- layout
  const root = h("div", "prefrl-pair");
  root.tabIndex = 0;
  root.setAttribute("role", "application");
  root.setAttribute("aria-label", "Clip pair: which clip is better?");
  // JupyterLab skips its own shortcuts for key events from inside this element.
  root.dataset.lmSuppressShortcuts = "true";
  el.appendChild(root);

  const stage = h("div", "prefrl-stage");
  const sides = {};
  for (const [side, title, hint] of [
    ["left", "LEFT", "← left"],
    ["right", "RIGHT", "right →"],
  ]) {
    const box = h("div", `prefrl-side prefrl-side-${side}`);
    const tag = h("div", "prefrl-tag");
    tag.appendChild(h("span", "prefrl-tag-name", title));
    tag.appendChild(h("span", "prefrl-tag-key", hint));
    const screen = h("div", "prefrl-screen");
    box.appendChild(tag);
    box.appendChild(screen);
    stage.appendChild(box);
    sides[side] = screen;
  }
  function applySize() {
    const [w, hgt] = model.get("screen_size") || [256, 256];
    for (const screen of Object.values(sides)) {
      screen.style.width = `${w}px`;
      screen.style.height = `${hgt}px`;
    }
  }
  applySize();
  const waiting = h("div", "prefrl-waiting", "preparing clips…");
  stage.appendChild(waiting);
  root.appendChild(stage);

  const transport = h("div", "prefrl-transport");
  const playBtn = h("button", "prefrl-play", "❚❚ Pause");
  const backBtn = h("button", "prefrl-step-back", "◀ frame");
  const fwdBtn = h("button", "prefrl-step-fwd", "frame ▶");
  const speedLabel = h("label", "prefrl-speed-label", "speed ");
  const speedSel = h("select", "prefrl-speed");
  for (const s of SPEEDS) {
    const opt = h("option", "", `${s}×`);
    opt.value = String(s);
    if (s === 1) opt.selected = true;
    speedSel.appendChild(opt);
  }
  speedLabel.appendChild(speedSel);
  const frameInfo = h("span", "prefrl-frame", "");
  for (const node of [playBtn, backBtn, fwdBtn, speedLabel, frameInfo]) transport.appendChild(node);
  root.appendChild(transport);

  const answers = h("div", "prefrl-answers");
  const answerButtons = {};
  for (const [label, cls, text, hint] of BUTTONS) {
    const btn = h("button", `prefrl-answer ${cls}`);
    btn.appendChild(h("span", "prefrl-answer-text", text));
    btn.appendChild(h("span", "prefrl-answer-key", hint));
    btn.dataset.label = label;
    answers.appendChild(btn);
    answerButtons[label] = btn;
  }
  const undoBtn = h("button", "prefrl-undo");
  undoBtn.appendChild(h("span", "prefrl-answer-text", "Undo"));
  undoBtn.appendChild(h("span", "prefrl-answer-key", "u"));
  answers.appendChild(undoBtn);
  root.appendChild(answers);

  const why = h("div", "prefrl-why", "");
  const notice = h("div", "prefrl-notice", "");
  const focusHint = h("div", "prefrl-focus-hint", "Click the panel to answer with the keyboard.");
  root.appendChild(why);
  root.appendChild(notice);
  root.appendChild(focusHint);

  // Buttons must not keep the focus: space on a focused button would click it again.
  for (const btn of root.querySelectorAll("button")) {
    btn.tabIndex = -1;
    btn.addEventListener("mousedown", (e) => e.preventDefault());
  }

  // ----------------------------------------------------------------- slots
  // Two sets of videos: the one on screen and the one holding the next pair.
  function makeSlot(name) {
    const slot = {
      name,
      token: null,
      queryId: null,
      pair: null,
      urls: [],
      left: makeVideo("left"),
      right: makeVideo("right"),
      loaded: { left: false, right: false },
      ready: false,
      unavailable: null,
    };
    slot.left.classList.add(`prefrl-slot-${name}`);
    slot.right.classList.add(`prefrl-slot-${name}`);
    sides.left.appendChild(slot.left);
    sides.right.appendChild(slot.right);
    for (const side of ["left", "right"]) {
      slot[side].addEventListener("loadeddata", () => {
        slot.loaded[side] = true;
        if (slot.loaded.left && slot.loaded.right && !slot.ready) {
          slot.ready = true;
          if (slot === shown) onShownReady();
          refresh();
        }
      });
      slot[side].addEventListener("error", () => {
        const video = slot[side];
        // Errors of a clip already swapped out (src removed) are not the person's concern.
        if (slot.token === null || !video.error || !slot.urls.includes(video.currentSrc)) return;
        const code = video.error.code;
        setNotice(
          `This browser cannot play the ${side} clip (media error ${code}). ` +
            "The clips are H.264 MP4: use Chromium, Chrome, Firefox, Edge or Safari.",
          true,
        );
      });
    }
    return slot;
  }

  function unload(slot) {
    for (const side of ["left", "right"]) {
      slot[side].pause();
      slot[side].removeAttribute("src");
      slot[side].load();
    }
    for (const url of slot.urls) URL.revokeObjectURL(url);
    Object.assign(slot, {
      token: null, queryId: null, pair: null, urls: [], ready: false, unavailable: null,
    });
    slot.loaded = { left: false, right: false };
  }

  function load(slot, pair) {
    unload(slot);
    slot.token = pair.token;
    slot.queryId = pair.query_id;
    slot.pair = pair;
    if (pair.clips_unavailable || !pair.left_clip || !pair.right_clip) {
      slot.unavailable = pair.clips_unavailable || "no clips for this pair";
      slot.ready = true;
      return;
    }
    for (const side of ["left", "right"]) {
      const url = URL.createObjectURL(new Blob([pair[`${side}_clip`]], { type: "video/mp4" }));
      slot.urls.push(url);
      slot[side].playbackRate = rate;
      slot[side].src = url;
      slot[side].load();
    }
  }

  let shown = makeSlot("a");
  let spare = makeSlot("b");
  let rate = 1;
  let playing = true;
  let shownAt = null; // performance.now() when both clips of the shown pair could play
  const answered = new Set(); // tokens answered in this view
  let lastAnswered = null; // query id of the last answer sent from here
  let noticeTimer = null;

  function setNotice(text, sticky) {
    notice.textContent = text || "";
    notice.classList.toggle("prefrl-notice-on", Boolean(text));
    if (noticeTimer) clearTimeout(noticeTimer);
    noticeTimer = null;
    if (text && !sticky) noticeTimer = setTimeout(() => setNotice(""), 4000);
  }

  function showSlot(slot) {
    for (const s of [shown, spare]) {
      const on = s === slot;
      s.left.classList.toggle("prefrl-visible", on);
      s.right.classList.toggle("prefrl-visible", on);
    }
  }

  function onShownReady() {
    shownAt = performance.now();
    for (const side of ["left", "right"]) {
      // A preloaded clip is at 0 already; seeking anyway would hide its frame until
      // the seek completes.
      if (shown[side].currentTime !== 0) shown[side].currentTime = 0;
      shown[side].playbackRate = rate;
    }
    if (playing) playBoth();
  }

  function playBoth() {
    for (const side of ["left", "right"]) {
      const p = shown[side].play();
      // A rejected play() (autoplay policy, pair swapped meanwhile) is not an error.
      if (p && p.catch) p.catch(() => {});
    }
  }

  function pauseBoth() {
    shown.left.pause();
    shown.right.pause();
  }

  function display(pair) {
    // Put `pair` on screen: from the spare slot when it is already loaded there.
    pauseBoth();
    if (spare.token === pair.token) {
      const old = shown;
      shown = spare;
      spare = old;
      unload(spare);
    } else {
      load(shown, pair);
    }
    shownAt = null;
    playing = true; // every pair starts playing, even after the last one was paused
    showSlot(shown);
    if (shown.ready) onShownReady();
  }

  // -------------------------------------------------------------- syncing
  function openPairs() {
    return (model.get("pairs") || []).filter((p) => !answered.has(p.token));
  }

  function refresh() {
    const open = openPairs();
    const current = open[0] || null;
    const next = open[1] || null;
    if (!current) {
      if (shown.token !== null) {
        pauseBoth();
        unload(shown);
        shownAt = null;
      }
    } else if (shown.token !== current.token) {
      display(current);
    }
    if (next && spare.token !== next.token) load(spare, next);
    if (!next && spare.token !== null && (!current || spare.token !== current.token)) {
      unload(spare);
    }
    // Forget tokens Python no longer lists, so the set stays small.
    const listed = new Set((model.get("pairs") || []).map((p) => p.token));
    for (const t of [...answered]) if (!listed.has(t)) answered.delete(t);

    const hasPair = shown.token !== null;
    const waitingText = model.get("waiting_text") || "preparing clips…";
    waiting.textContent = hasPair && shown.unavailable ? shown.unavailable : waitingText;
    waiting.classList.toggle("prefrl-visible", !hasPair || Boolean(shown.unavailable));
    root.classList.toggle("prefrl-has-pair", hasPair);
    root.classList.toggle("prefrl-ready", hasPair && shown.ready && shownAt !== null);
    root.dataset.token = shown.token || "";
    root.dataset.queryId = shown.queryId === null ? "" : String(shown.queryId);
    root.dataset.upcoming = spare.token && spare.ready ? spare.token : "";
    for (const btn of Object.values(answerButtons)) btn.disabled = !hasPair;
    undoBtn.disabled = !model.get("can_undo");
    why.textContent = hasPair ? shown.pair.asked || "" : "";
    playBtn.textContent = playing ? "❚❚ Pause" : "▶ Play";
    updateFrameInfo();
  }

  // ------------------------------------------------------------- playback
  let rafId = null;
  function clipFps() {
    // The rate the clip was encoded at, from its own length: Python's fps may be rounded.
    const d = shown.left.duration;
    const n = shown.pair ? shown.pair.n_frames : 0;
    if (n && Number.isFinite(d) && d > 0) return n / d;
    return (shown.pair && shown.pair.fps) || 30;
  }

  function tick() {
    rafId = requestAnimationFrame(tick);
    if (!shown.token || !shown.ready || shown.unavailable) return;
    const fps = clipFps();
    const a = shown.left;
    const b = shown.right;
    const dur = a.duration;
    if (playing && !a.paused && Number.isFinite(dur) && dur > 0) {
      // Keep the right clip on the left clip's frame; the drift is taken modulo the
      // clip length so the two loop wraps, a frame apart, don't count as drift.
      let d = (a.currentTime - b.currentTime) % dur;
      if (d > dur / 2) d -= dur;
      if (d < -dur / 2) d += dur;
      if (Math.abs(d) > 1 / fps) b.currentTime = a.currentTime;
      if (b.paused) playBoth();
    }
    updateFrameInfo();
  }
  rafId = requestAnimationFrame(tick);

  function frameCount() {
    if (!shown.pair) return 0;
    return shown.pair.n_frames || Math.round((shown.left.duration || 0) * clipFps());
  }

  function currentFrame() {
    const last = Math.max(frameCount() - 1, 0);
    return Math.min(last, Math.floor(shown.left.currentTime * clipFps() + 1e-3));
  }

  function updateFrameInfo() {
    if (!shown.token || shown.unavailable) {
      frameInfo.textContent = "";
      return;
    }
    frameInfo.textContent = `frame ${currentFrame() + 1} / ${frameCount()}`;
  }

  function setPlaying(on) {
    playing = on;
    if (on) playBoth();
    else pauseBoth();
    refresh();
  }

  function stepFrame(delta) {
    if (!shown.token || shown.unavailable) return;
    setPlaying(false);
    const n = frameCount();
    const fps = clipFps();
    const f = (currentFrame() + delta + n) % n;
    // Seek to the middle of the frame so rounding never shows its neighbour.
    const t = (f + 0.5) / fps;
    shown.left.currentTime = t;
    shown.right.currentTime = t;
    frameInfo.textContent = `frame ${f + 1} / ${n}`;
  }

  function setRate(r) {
    rate = r;
    for (const s of [shown, spare]) {
      s.left.playbackRate = r;
      s.right.playbackRate = r;
    }
  }

  // -------------------------------------------------------------- answers
  function canAnswer() {
    if (!shown.token || !shown.ready || shownAt === null) return false;
    if (answered.has(shown.token)) return false;
    // Ignore an answer that comes too soon after the pair appeared: that is the second
    // click of a double click or a key bounce, not a judgement of this pair.
    return performance.now() - shownAt >= (model.get("min_dwell_ms") || 0);
  }

  function submit(message) {
    if (!canAnswer()) return false;
    const token = shown.token;
    const queryId = shown.queryId;
    const responseTime = (performance.now() - shownAt) / 1000;
    answered.add(token);
    lastAnswered = queryId;
    refresh(); // the next pair is on screen before Python has heard of the answer
    model.send({ ...message, query_id: queryId, token, response_time: responseTime });
    return true;
  }

  function sendUndo() {
    if (!model.get("can_undo")) return;
    model.send({ type: "undo", query_id: lastAnswered });
    lastAnswered = null;
  }

  for (const [label, btn] of Object.entries(answerButtons)) {
    btn.addEventListener("click", (event) => {
      root.focus({ preventScroll: true });
      if (event.detail > 1) return; // the second click of a double click
      submit({ type: "answer", label });
    });
  }
  undoBtn.addEventListener("click", (event) => {
    root.focus({ preventScroll: true });
    if (event.detail > 1) return;
    sendUndo();
  });
  playBtn.addEventListener("click", () => {
    root.focus({ preventScroll: true });
    setPlaying(!playing);
  });
  backBtn.addEventListener("click", () => {
    root.focus({ preventScroll: true });
    stepFrame(-1);
  });
  fwdBtn.addEventListener("click", () => {
    root.focus({ preventScroll: true });
    stepFrame(1);
  });
  speedSel.addEventListener("change", () => {
    setRate(Number(speedSel.value));
    root.focus({ preventScroll: true });
  });

  // Keys: the map comes from Python (ClipPair.keymap) so both sides agree on it.
  function onKeydown(event) {
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    if (isTypingTarget(event.target)) return;
    const action = (model.get("keymap") || {})[keyName(event)];
    if (!action) return;
    // Handled here: keep JupyterLab from also moving between cells or scrolling.
    event.preventDefault();
    event.stopPropagation();
    if (event.repeat) return; // a held key answers once
    if (action === "play_pause") setPlaying(!playing);
    else if (action === "step_back") stepFrame(-1);
    else if (action === "step_forward") stepFrame(1);
    else if (action === "undo") sendUndo();
    else submit({ type: "key", key: keyName(event) });
  }

  // Listen on the whole panel when there is one, so keys work wherever it has focus.
  let keyTarget = root;
  function updateFocusHint() {
    focusHint.classList.toggle("prefrl-visible", !keyTarget.contains(document.activeElement));
  }
  // Focus moves after focusout: look once it has landed. A move the person made (a click
  // or a key just before) stands; one the page made on its own, such as JupyterLab's Run
  // All focusing each cell it reaches, is undone while answers are wanted, so the next key
  // still answers. Another panel or a text field keeps a focus it was given.
  let lastInput = -Infinity;
  const noteInput = (event) => {
    if (!keyTarget.contains(event.target)) lastInput = performance.now();
  };
  const keepsFocus = (node) => Boolean(node) && node !== document.body
    && (keyTarget.contains(node) || isTypingTarget(node)
        || Boolean(node.closest && node.closest(".prefrl-pair")));
  const onFocusOut = (event) => {
    const byPerson = performance.now() - lastInput < 500;
    const takeBack = !byPerson && model.get("labelling") && !keepsFocus(event.relatedTarget);
    setTimeout(() => {
      if (takeBack && root.isConnected && !keepsFocus(document.activeElement)) {
        root.focus({ preventScroll: true });
      }
      updateFocusHint();
    }, 0);
  };
  function attachKeys() {
    const panel = el.closest(".prefrl-panel");
    keyTarget = panel || root;
    if (panel && !panel.hasAttribute("tabindex")) panel.tabIndex = 0;
    if (panel) panel.dataset.lmSuppressShortcuts = "true";
    keyTarget.addEventListener("keydown", onKeydown);
    keyTarget.addEventListener("focusin", updateFocusHint);
    keyTarget.addEventListener("focusout", onFocusOut);
    document.addEventListener("pointerdown", noteInput, true);
    document.addEventListener("keydown", noteInput, true);
    updateFocusHint();
  }
  // The view is attached to the page after render() returns.
  const attachTimer = setTimeout(attachKeys, 0);

  // ------------------------------------------------------------- messages
  function onMessage(msg) {
    if (msg && msg.type === "notice") setNotice(msg.text, false);
    if (msg && msg.type === "focus") root.focus({ preventScroll: true });
  }

  model.on("change:pairs", refresh);
  model.on("change:screen_size", applySize);
  model.on("change:waiting_text", refresh);
  model.on("change:can_undo", refresh);
  model.on("msg:custom", onMessage);
  refresh();
  showSlot(shown);

  return () => {
    clearTimeout(attachTimer);
    if (rafId !== null) cancelAnimationFrame(rafId);
    keyTarget.removeEventListener("keydown", onKeydown);
    keyTarget.removeEventListener("focusin", updateFocusHint);
    keyTarget.removeEventListener("focusout", onFocusOut);
    document.removeEventListener("pointerdown", noteInput, true);
    document.removeEventListener("keydown", noteInput, true);
    model.off("change:pairs", refresh);
    model.off("change:screen_size", applySize);
    model.off("change:waiting_text", refresh);
    model.off("change:can_undo", refresh);
    model.off("msg:custom", onMessage);
    unload(shown);
    unload(spare);
  };
}

export default { render };
