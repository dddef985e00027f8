// Showing API problems next to the offending control.
//
// The server names the field at fault with a JSON pointer into the request body
// (`/noise/sigma_v`, `/trajectory/data`, …). The table maps pointer prefixes to the control
// that produced that part of the body; the longest matching prefix wins.

const POINTER_TO_CONTROL = [
  ['/noise/sigma_v', 'sigma_v'],
  ['/noise/sigma_theta', 'sigma_theta'],
  ['/noise/sigma_beta', 'sigma_beta'],
  ['/noise/distribution', 'distribution'],
  ['/noise', 'noise-fieldset'],
  ['/models', 'models-fieldset'],
  ['/input', 'input'],
  ['/every', 'every'],
  ['/confidence', 'confidence'],
  ['/initial_heading_sd', 'initial_heading_sd'],
  ['/initial_heading', 'initial_heading'],
  ['/trajectory/timestamps', 'timestamps'],
  ['/trajectory/format', 'format'],
  ['/trajectory', 'file'], // replaced by 'source' when the trajectory is a bundled sample
  ['/runs', 'runs'],
  ['/honesty_lengths', 'honesty-lengths'],
  ['/seed', 'seed'],
];

function matches(pointer, prefix) {
  return pointer === prefix || pointer.startsWith(prefix + '/');
}

/** The id of the control a pointer belongs to, or null (a whole-body problem). */
export function controlForPointer(pointer, { trajectoryControl = 'file' } = {}) {
  let best = null;
  for (const [prefix, id] of POINTER_TO_CONTROL) {
    if (matches(pointer, prefix) && (!best || prefix.length > best[0].length)) best = [prefix, id];
  }
  if (!best) return null;
  return best[1] === 'file' ? trajectoryControl : best[1];
}

/** Remove every field message inside `root` (a form or section). */
export function clearErrors(root) {
  for (const p of root.querySelectorAll('.field-error, .form-error')) {
    p.hidden = true;
    p.textContent = '';
  }
  for (const el of root.querySelectorAll('[aria-invalid="true"]')) el.removeAttribute('aria-invalid');
}

/**
 * Show a ProblemError (or any Error): each `errors[]` entry beside its control, the rest in
 * `generalEl`. Focuses the first offending control so keyboard and screen-reader users land on it.
 */
export function showProblem(err, generalEl, options = {}) {
  const problem = err.problem || { title: 'Error', detail: String(err.message || err) };
  const general = [];
  let first = null;
  const fields = Array.isArray(problem.errors) ? problem.errors : [];
  for (const { pointer = '', detail = '' } of fields) {
    const id = controlForPointer(pointer, options);
    const control = id && document.getElementById(id);
    const slot = control && document.getElementById(`${id}-error`);
    if (!control || !slot) {
      general.push(pointer ? `${pointer}: ${detail}` : detail);
      continue;
    }
    // Keep the pointer's tail (e.g. "/data: line 12 …" or "/v/3") — it says where in the file.
    const tail = pointer.startsWith('/trajectory/') && id !== 'timestamps' ? `${pointer.slice('/trajectory'.length)}: ` : '';
    slot.textContent = slot.textContent ? `${slot.textContent} ${tail}${detail}` : `${tail}${detail}`;
    slot.hidden = false;
    control.setAttribute('aria-invalid', 'true');
    first ??= control;
  }
  if (!fields.length || general.length) {
    const title = problem.title ? `${problem.title}: ` : '';
    generalEl.textContent = fields.length ? `${title}${general.join('; ')}` : `${title}${problem.detail || ''}`;
    generalEl.hidden = false;
  }
  if (first) {
    // A control inside a closed <details> cannot take focus: open it first.
    const details = first.closest('details');
    if (details) details.open = true;
    (first.matches('fieldset') ? first.querySelector('input') : first)?.focus();
  }
}
