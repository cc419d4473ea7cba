"use strict";
document.getElementById("login").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const err = document.getElementById("error");
  err.textContent = "";
  const body = {
    name: document.getElementById("name").value,
    password: document.getElementById("password").value,
  };
  try {
    const r = await fetch("/api/login", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    if (r.ok) { location.href = "/"; return; }
    err.textContent = (await r.json()).error || `login failed (${r.status})`;
  } catch (e) {
    err.textContent = "the console does not answer: " + e;
  }
});
