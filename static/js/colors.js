// One colour per model, used by every chart and legend (colour-blind-safe Okabe–Ito hues).
export const MODEL_COLORS = { exact: '#0072b2', paper: '#d55e00', linearized: '#009e73' };
export const MC_COLOR = '#222222';
export const NOMINAL_COLOR = '#13294b';
export const REFERENCE_COLOR = '#cc79a7';
export function modelColor(name) {
  return MODEL_COLORS[name] || '#6b6b6b';
}
