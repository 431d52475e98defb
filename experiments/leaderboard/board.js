// The leaderboard page (experiments/leaderboard/web.py): sort every table by any column,
// filter the rows by family and the sections by track.  Plain browser JavaScript, no
// library, no network.  Every cell holds its exact value in data-value.
(function () {
  "use strict";

  function cellValue(row, key, numeric) {
    var cell = row.querySelector('td[data-key="' + CSS.escape(key) + '"]');
    var text = cell ? cell.getAttribute("data-value") : "";
    if (text === null || text === "") return null;
    if (!numeric) return text;
    var value = parseFloat(text);
    return isNaN(value) ? null : value;
  }

  // Sort the rows of a table by the column of header th: missing values last, ties in
  // rank order (data-index); a column's first click is its best-first direction.
  function sortBy(table, th) {
    var key = th.getAttribute("data-key");
    var numeric = th.getAttribute("data-type") === "number";
    var current = th.getAttribute("aria-sort");
    var descending = current ? current === "ascending" : th.hasAttribute("data-descending");
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = cellValue(a, key, numeric), y = cellValue(b, key, numeric);
      if (x === null || y === null) {
        if (x !== y) return x === null ? 1 : -1;
      } else if (x !== y) {
        var order = numeric ? x - y : String(x).localeCompare(String(y));
        if (order !== 0) return descending ? -order : order;
      }
      return +a.getAttribute("data-index") - +b.getAttribute("data-index");
    });
    rows.forEach(function (row) { body.appendChild(row); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (cell) {
      cell.removeAttribute("aria-sort");
    });
    th.setAttribute("aria-sort", descending ? "descending" : "ascending");
  }

  function filter(root) {
    var track = root.querySelector("#pkm-track").value;
    var family = root.querySelector("#pkm-family").value;
    root.querySelectorAll("section.pkm-section").forEach(function (section) {
      section.hidden = track !== "" && section.getAttribute("data-track") !== track;
    });
    root.querySelectorAll("table.pkm-board-table tbody tr").forEach(function (row) {
      row.hidden = family !== "" && row.getAttribute("data-family") !== family;
    });
  }

  function init() {
    document.querySelectorAll("div.pkm-board").forEach(function (root) {
      // Once per page: Material's document$ also fires for the first page load.
      if (root.hasAttribute("data-ready")) return;
      root.setAttribute("data-ready", "");
      root.querySelectorAll("table.pkm-board-table").forEach(function (table) {
        Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th) {
          th.tabIndex = 0;
          th.addEventListener("click", function () { sortBy(table, th); });
          th.addEventListener("keydown", function (event) {
            if (event.key === "Enter" || event.key === " ") {
              event.preventDefault();
              sortBy(table, th);
            }
          });
        });
        var rank = table.tHead.querySelector('th[data-key="rank"]');
        if (rank) rank.setAttribute("aria-sort", "ascending");
      });
      root.querySelectorAll("select").forEach(function (select) {
        select.addEventListener("change", function () { filter(root); });
      });
      filter(root);
    });
  }

  if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", init);
  } else {
    init();
  }
  // Material for MkDocs' instant navigation swaps pages without a reload.
  if (typeof window.document$ !== "undefined" && window.document$.subscribe) {
    window.document$.subscribe(init);
  }
})();
