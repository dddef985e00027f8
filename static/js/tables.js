// Tables that fit a phone: each cell carries its column's header as `data-label`, so the
// narrow-screen style (style.css, `table.stack`) can show a row as a card of "label value" lines
// instead of cutting the table off at the right.

/** Label every body cell of `table` with its column header's text. */
export function labelCells(table) {
  const headers = [...table.tHead.rows[0].cells].map((c) => c.textContent.trim());
  for (const row of table.tBodies[0].rows) {
    if (row.cells.length !== headers.length) continue; // a "No result yet." row
    [...row.cells].forEach((cell, i) => { cell.dataset.label = headers[i]; });
  }
}
